"""`homeward calibrate` end to end: chessboard views rendered (OpenCV, a known pinhole camera
with a known radial distortion) and written as PNG files, calibrated by the command, and its
`[vision.camera]` section read back as the daemon would read it.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))

import homing_run  # noqa: E402

cv2 = pytest.importorskip("cv2")
np = pytest.importorskip("numpy")
BIN = homing_run.default_binary()
pytestmark = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")

W, H = 800, 600
K = np.array([[610.0, 0.0, 405.0], [0.0, 605.0, 296.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.12, 0.03, 0.0, 0.0, 0.0])
COLS, ROWS, SQUARE_MM = 9, 6, 30.0


def render_view(rx_deg: float, ry_deg: float, shift_m: tuple[float, float], dist_m: float) -> np.ndarray:
    """The board seen by the camera: every image pixel's ray back-projected (with the lens
    distortion) onto the board plane, black or white by the square it hits."""
    rx, ry = math.radians(rx_deg), math.radians(ry_deg)
    r = cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0]
    sq = SQUARE_MM / 1000.0
    centre = np.array([(COLS + 1) * sq / 2, (ROWS + 1) * sq / 2, 0.0])
    t = np.array([shift_m[0], shift_m[1], dist_m]) - r @ centre
    # Undistorted normalised ray of every pixel.
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    norm = cv2.undistortPoints(pix, K, DIST).reshape(-1, 2)
    rays = np.concatenate([norm, np.ones((norm.shape[0], 1))], axis=1)
    # Board frame: X = R^T (ray * s - t); the plane z = 0.
    rt = r.T
    o = -rt @ t
    d = rays @ rt.T
    s = -o[2] / d[:, 2]
    p = o[None, :] + s[:, None] * d
    ix, iy = np.floor(p[:, 0] / sq), np.floor(p[:, 1] / sq)
    inside = (ix >= 0) & (ix <= COLS) & (iy >= 0) & (iy <= ROWS) & (s > 0)
    margin = (ix >= -1) & (ix <= COLS + 1) & (iy >= -1) & (iy <= ROWS + 1) & (s > 0)
    img = np.full(u.size, 120, np.uint8)
    img[margin] = 255
    img[inside & ((ix + iy) % 2 == 0)] = 0
    return cv2.GaussianBlur(img.reshape(H, W), (3, 3), 0.6)


def test_calibrate_recovers_the_camera_from_rendered_images(tmp_path: Path) -> None:
    poses = [(0, 0, (0.0, 0.0), 0.55), (25, 0, (0.08, 0.05), 0.6), (-25, 0, (-0.08, -0.05), 0.6),
             (0, 25, (0.1, -0.06), 0.6), (0, -25, (-0.1, 0.06), 0.6), (20, 20, (0.12, 0.08), 0.65),
             (-20, 20, (-0.12, 0.08), 0.65), (20, -20, (0.12, -0.08), 0.65), (-20, -20, (-0.12, -0.08), 0.65),
             (10, -30, (0.0, 0.1), 0.6), (-30, 10, (0.0, -0.1), 0.6),
             # Towards the corners and edges of the image, as a calibration set must.
             (10, 10, (0.24, 0.17), 0.6), (-10, 10, (-0.24, 0.17), 0.6), (10, -10, (0.24, -0.17), 0.6),
             (-10, -10, (-0.24, -0.17), 0.6), (0, 15, (0.26, 0.0), 0.6), (0, -15, (-0.26, 0.0), 0.6),
             (15, 0, (0.0, 0.19), 0.6), (-15, 0, (0.0, -0.19), 0.6)]
    files = []
    for i, (ax, ay, shift, d) in enumerate(poses):
        f = tmp_path / f"board-{i:02d}.png"
        assert cv2.imwrite(str(f), render_view(ax, ay, shift, d))
        files.append(f)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((H, W), 90, np.uint8))
    out = subprocess.run([str(BIN), "calibrate", "--board", f"{COLS}x{ROWS}", "--square-mm", str(SQUARE_MM),
                          *map(str, files), str(blank)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "skipped" in out.stderr and "blank.png" in out.stderr, out.stderr
    cam = tomllib.loads(out.stdout)["vision"]["camera"]
    assert (cam["width_px"], cam["height_px"]) == (W, H)
    assert cam["fx_px"] == pytest.approx(K[0, 0], rel=0.01), out.stdout
    assert cam["fy_px"] == pytest.approx(K[1, 1], rel=0.01), out.stdout
    assert cam["cx_px"] == pytest.approx(K[0, 2], abs=4.0) and cam["cy_px"] == pytest.approx(K[1, 2], abs=4.0), out.stdout
    assert cam["distortion"][4] == 0.0, "k3 is held at 0 by default"
    # The lens model: k1 and k2 trade off against each other over views that do not reach
    # the corners, so the coefficients are not compared; what the daemon does with them is.
    # Pixels of the middle 80 % of the image, undistorted with the true and with the
    # calibrated model, agree within 1.5 px (the true distortion moves them up to 22 px;
    # measured 1.2 px with the 19 views below, 8.9 px with the first 11 alone, which stay
    # away from the image's edges).
    k_est = np.array([[cam["fx_px"], 0, cam["cx_px"]], [0, cam["fy_px"], cam["cy_px"]], [0, 0, 1]])
    u, v = np.meshgrid(np.linspace(0.1 * W, 0.9 * W, 17), np.linspace(0.1 * H, 0.9 * H, 13))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    true = cv2.undistortPoints(pts, K, DIST, P=K).reshape(-1, 2)
    est = cv2.undistortPoints(pts, k_est, np.array(cam["distortion"]), P=K).reshape(-1, 2)
    moved = np.hypot(*(true - pts.reshape(-1, 2)).T).max()
    err = np.hypot(*(true - est).T).max()
    assert moved > 15.0 and err < 1.5, (moved, err, out.stdout)
    assert f"{len(files)} views used, 1 skipped" in out.stdout, out.stdout
    # The section is one the daemon accepts.
    cfg = tmp_path / "homeward.toml"
    cfg.write_text(out.stdout.replace("[vision.camera]", '[vision]\nframes = "device:0"\n\n[vision.camera]'))
    check = subprocess.run([str(BIN), "check-config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
