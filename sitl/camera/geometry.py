"""Frames, rotations and the pinhole (+ radial distortion) camera model.

Conventions (see README-camera.md, "Conventions"):

* World: local ENU, x east, y north, z up (m); the ground is the plane z = 0.
* Body: FRD (x forward, y right, z down). Attitude = MAVLink ATTITUDE Euler
  angles, intrinsic Z-Y-X: ``R_ned_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)``;
  yaw 0 = nose north, positive clockwise seen from above (90 deg = east);
  pitch positive nose up; roll positive right wing down.
* Camera: OpenCV optical frame (x right along image columns, y down along
  image rows, z forward along the optical axis). The default nadir mount has
  the optical axis along body +z (down) and the image top towards the nose:
  at yaw 0 and level attitude the image is a north-up map (right = east).
* Pixels: OpenCV convention, pixel centres at integer coordinates, (0, 0) is
  the centre of the top-left pixel; default principal point is the image
  centre ``((W-1)/2, (H-1)/2)``.
* Distortion: OpenCV radial model on normalised coordinates,
  ``x_d = x_u * (1 + k1 r^2 + k2 r^4)``, r^2 = x_u^2 + y_u^2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

R_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Columns = camera axes expressed in body FRD: x_cam = body right, y_cam = body backward, z_cam = body down.
R_BODY_CAM_NADIR = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_ned_from_body(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Body FRD -> local NED rotation from aviation Euler angles (Z-Y-X)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def mount_rotation(roll_rad: float = 0.0, pitch_rad: float = 0.0, yaw_rad: float = 0.0) -> np.ndarray:
    """Camera -> body rotation for a camera mounted at the given FRD Euler angles
    relative to the nadir mount. ``mount_rotation()`` is the nadir mount; e.g.
    ``mount_rotation(pitch_rad=+0.2)`` tilts the optical axis 0.2 rad towards the nose."""
    return rot_ned_from_body(roll_rad, pitch_rad, yaw_rad) @ R_BODY_CAM_NADIR


@dataclass
class CameraModel:
    """Pinhole camera with optional radial distortion, mounted on the body.

    ``fx = fy = (width/2) / tan(hfov/2)`` (square pixels; ``hfov_deg`` is the
    horizontal field of view of the undistorted pinhole).
    """

    width_px: int = 640
    height_px: int = 480
    hfov_deg: float = 90.0
    k1: float = 0.0
    k2: float = 0.0
    R_body_cam: np.ndarray = field(default_factory=lambda: R_BODY_CAM_NADIR.copy())
    cx_px: float | None = None
    cy_px: float | None = None

    def __post_init__(self) -> None:
        if not (1.0 < self.hfov_deg < 175.0):
            raise ValueError("hfov_deg must be in (1, 175)")
        self.fx_px = (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        self.fy_px = self.fx_px
        if self.cx_px is None:
            self.cx_px = (self.width_px - 1) / 2.0
        if self.cy_px is None:
            self.cy_px = (self.height_px - 1) / 2.0
        self.R_body_cam = np.asarray(self.R_body_cam, dtype=np.float64)
        self._grid: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return self.k1 != 0.0 or self.k2 != 0.0

    def intrinsics(self) -> dict:
        """Intrinsics as a JSON-friendly dict (px)."""
        return {"width_px": self.width_px, "height_px": self.height_px, "fx_px": self.fx_px, "fy_px": self.fy_px,
                "cx_px": self.cx_px, "cy_px": self.cy_px, "k1": self.k1, "k2": self.k2, "hfov_deg": self.hfov_deg,
                "R_body_cam": self.R_body_cam.round(12).tolist()}

    # ---- distortion -------------------------------------------------------------
    def distort_normalized(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted -> distorted normalised coordinates."""
        r2 = xn * xn + yn * yn
        f = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        return xn * f, yn * f

    def undistort_normalized(self, xd: np.ndarray, yd: np.ndarray, iters: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Distorted -> undistorted normalised coordinates (fixed-point iteration)."""
        xu, yu = np.array(xd, dtype=np.float64), np.array(yd, dtype=np.float64)
        if not self.has_distortion:
            return xu, yu
        for _ in range(iters):
            r2 = xu * xu + yu * yu
            f = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
            xu, yu = xd / f, yd / f
        return xu, yu

    def undistorted_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """For every output (distorted) pixel, its ideal pinhole pixel coordinates (float32 H x W each)."""
        if self._grid is None:
            u, v = np.meshgrid(np.arange(self.width_px, dtype=np.float64), np.arange(self.height_px, dtype=np.float64))
            xu, yu = self.undistort_normalized((u - self.cx_px) / self.fx_px, (v - self.cy_px) / self.fy_px)
            self._grid = ((xu * self.fx_px + self.cx_px).astype(np.float32), (yu * self.fy_px + self.cy_px).astype(np.float32))
        return self._grid

    def pixel_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted normalised image coordinates (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xu, yu = self.undistort_normalized((uv[:, 0] - self.cx_px) / self.fx_px, (uv[:, 1] - self.cy_px) / self.fy_px)
        return np.stack([xu, yu], axis=1)

    def normalized_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (N, 2) -> distorted pixels (N, 2)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        xd, yd = self.distort_normalized(xy[:, 0], xy[:, 1])
        return np.stack([xd * self.fx_px + self.cx_px, yd * self.fy_px + self.cy_px], axis=1)


def rot_enu_from_cam(roll_rad: float, pitch_rad: float, yaw_rad: float, cam: CameraModel) -> np.ndarray:
    """Camera optical frame -> ENU rotation for a body attitude."""
    return R_ENU_NED @ rot_ned_from_body(roll_rad, pitch_rad, yaw_rad) @ cam.R_body_cam


def _pose_tuple(pose) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    c = np.array([pose.x_e_m, pose.y_n_m, pose.z_u_m], dtype=np.float64)
    return c, np.array([pose.roll_rad, pose.pitch_rad, pose.yaw_rad], dtype=np.float64)


def homography_ground_to_image(pose, cam: CameraModel) -> np.ndarray:  # noqa: ANN001
    """3x3 H mapping ground (x_e_m, y_n_m, 1) to *undistorted* pixel coordinates (homogeneous)."""
    c, att = _pose_tuple(pose)
    r_ce = rot_enu_from_cam(*att, cam).T  # ENU -> camera
    m = np.column_stack([r_ce[:, 0], r_ce[:, 1], -r_ce @ c])
    return cam.K @ m


def unproject(h_img_from_plane: np.ndarray, gu: np.ndarray, gv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plane coordinates (float64; inf / NaN where the plane is not seen) of the undistorted
    pixels ``gu, gv`` through the inverse of a plane-to-image homography."""
    hm = np.linalg.inv(h_img_from_plane)
    gu, gv = np.asarray(gu, dtype=np.float64), np.asarray(gv, dtype=np.float64)
    den = hm[2, 0] * gu + hm[2, 1] * gv + hm[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return (hm[0, 0] * gu + hm[0, 1] * gv + hm[0, 2]) / den, (hm[1, 0] * gu + hm[1, 1] * gv + hm[1, 2]) / den


def ground_to_pixel(pose, cam: CameraModel, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """Project ground points (N, 2) (z = 0) to distorted pixels (N, 2); also returns an in-front mask."""
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    c, att = _pose_tuple(pose)
    r_ce = rot_enu_from_cam(*att, cam).T
    pts = np.column_stack([xy, np.zeros(len(xy))]) - c
    pc = pts @ r_ce.T
    front = pc[:, 2] > 1e-9
    z = np.where(front, pc[:, 2], np.nan)
    return cam.normalized_to_pixel(np.stack([pc[:, 0] / z, pc[:, 1] / z], axis=1)), front


def pixel_rays_enu(pose, cam: CameraModel, uv: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Unit line-of-sight vectors in ENU (N, 3) for distorted pixels (N, 2)."""
    xy = cam.pixel_to_normalized(uv)
    _, att = _pose_tuple(pose)
    d = np.column_stack([xy, np.ones(len(xy))]) @ rot_enu_from_cam(*att, cam).T
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def pixel_to_ground(pose, cam: CameraModel, uv: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Intersect the lines of sight of distorted pixels (N, 2) with the ground; NaN where they miss."""
    c, _ = _pose_tuple(pose)
    d = pixel_rays_enu(pose, cam, uv)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 2] < -1e-12, -c[2] / d[:, 2], np.nan)
    return np.stack([c[0] + t * d[:, 0], c[1] + t * d[:, 1]], axis=1)
