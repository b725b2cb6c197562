"""Command line of the SITL camera renderer (entry point: sitl/camera_renderer.py).

Modes (pose source x output):

* live:    ``--pose-udp-port P`` (default when no other source is given)
           -> TCP stream ``--tcp-port`` (+ optional ``--truth-out``, ``--out``)
* offline: ``--trajectory FILE.jsonl`` or ``--leg straight|curve ...``
           -> ``--out DIR`` (PNG sequence + timestamps.csv + camera.json)
              and/or ``--tcp-port`` (paced at wall-clock rate), ``--truth-out``
* tools:   ``--benchmark N``, ``--describe-world X0,Y0,X1,Y1``, ``--region-at X,Y``,
           ``--write-trajectory FILE`` (with ``--leg``)

Machine-readable events go to stdout as JSON lines (``listening``, ``done``);
logs go to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from typing import Callable, TextIO

import cv2
import numpy as np

from .geometry import CameraModel, mount_rotation
from .layout import BLOCK_KINDS
from .pose import Pose, PoseBuffer, Trajectory, UdpPoseReceiver, generate_leg
from .protocol import PIXEL_BGR8, PIXEL_GRAY8, FrameHeader
from .sun import sun_later
from .regions import Region
from .render import Frame, Renderer, RenderOptions
from .sensor import SensorConfig, SensorModel
from . import timestrip
from .server import FrameServer
from .world import World, WorldConfig

log = logging.getLogger("camera")

DEFAULT_TCP_PORT = 5610
DEFAULT_POSE_UDP_PORT = 5611
SUN_PREFETCH_LEAD_S = 5.0
"""Live with ``--sun-change-at-s T``: from T minus this on, the idle time between frames also
prefetches the later-sun world's tiles (same footprint / look-ahead / tilt envelope), so that
the change shows the later sun without haze. Measured (hard world, 15 Hz, 60-90 m, 5-8 m/s):
10-17 tiles after 0.5 s, 20-24 after 1 s (the footprint and its look-ahead span 16-30), 88-122
by the change (the 40 deg tilt envelope spans 144); a longer lead keeps two caches longer."""


def _floats(s: str, n: int) -> list[float]:
    v = [float(x) for x in s.split(",")]
    if len(v) != n:
        raise argparse.ArgumentTypeError(f"expected {n} comma-separated numbers, got {s!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="camera_renderer.py", description="SITL downward camera renderer (see sitl/README-camera.md)")
    g = p.add_argument_group("world")
    g.add_argument("--seed", type=int, default=1, help="world / sensor seed (default 1)")
    g.add_argument("--world-res-m", type=float, default=0.125, help="texture ground resolution, m/px (default 0.125)")
    g.add_argument("--relief-m", type=float, default=0.0,
                   help="terrain relief: hills within +-R m of the home ground (sitl/terrain.py; default 0 = flat)")
    g.add_argument("--terrain-seed", type=int, default=None,
                   help="seed of the relief (default: --seed); give the fake autopilot's --terrain-seed the same")
    g.add_argument("--cache-tiles", type=int, default=192, help="tile cache size in tiles (~0.7 MiB each; default 192)")
    g.add_argument("--sun-azimuth-deg", type=float, default=150.0,
                   help="direction towards the sun, clockwise from north (default 150): shadows and roof shading")
    g.add_argument("--sun-elevation-deg", type=float, default=55.0, help="sun elevation (default 55)")
    g.add_argument("--sun-later-min", type=float, default=0.0,
                   help="lighting change: the sun as it stands this many minutes later (48 deg N; "
                        "sitl/camera/sun.py), e.g. 60 for a homing an hour after the mapping")
    g.add_argument("--sun-change-at-s", type=float, default=None,
                   help="with --sun-later-min: frames before this time (s, the pose time base) keep the "
                        "sun of --sun-azimuth-deg / --sun-elevation-deg, later ones get the moved sun "
                        "(a lighting change within one flight, e.g. at the GPS cut)")
    g.add_argument("--parallax", action="store_true",
                   help="buildings and tree crowns drawn at their height: true parallax, walls, occlusion "
                        "(sitl/camera/raised.py; default: flat on the ground)")
    g.add_argument("--vegetation-noise", type=float, default=0.0,
                   help="wind on grass, fields and trees: their texture multiplied by noise of this amplitude, "
                        "redrawn every 0.25 s (e.g. 0.15; default 0 = still)")
    g = p.add_argument_group("camera")
    g.add_argument("--width", type=int, default=640)
    g.add_argument("--height", type=int, default=480)
    g.add_argument("--hfov-deg", type=float, default=90.0, help="horizontal field of view (default 90)")
    g.add_argument("--k1", type=float, default=0.0, help="radial distortion k1 (OpenCV model)")
    g.add_argument("--k2", type=float, default=0.0, help="radial distortion k2")
    g.add_argument("--mount-rpy-deg", default="0,0,0",
                   help="camera mount roll,pitch,yaw relative to the nadir mount, deg (FRD Euler; default 0,0,0)")
    g.add_argument("--color", action="store_true", help="output BGR8 instead of GRAY8")
    g.add_argument("--max-range-m", type=float, default=350.0, help="lines of sight longer than this show haze")
    g = p.add_argument_group("sensor")
    g.add_argument("--exposure-ms", type=float, default=5.0, help="nominal exposure time (default 5 ms)")
    g.add_argument("--read-noise-dn", type=float, default=2.0)
    g.add_argument("--shot-noise", type=float, default=0.12, help="shot-noise variance per DN of signal (DN^2/DN)")
    g.add_argument("--vignetting", type=float, default=0.25, help="corner fall-off (0 = none)")
    g.add_argument("--optics-blur-px", type=float, default=0.6)
    g.add_argument("--no-exposure-changes", action="store_true")
    g.add_argument("--no-motion-blur", action="store_true")
    g.add_argument("--no-sensor", action="store_true", help="ideal images: no blur, noise, exposure or vignetting")
    g = p.add_argument_group("pose source")
    g.add_argument("--pose-udp-port", type=int, default=None,
                   help=f"live: JSON pose datagrams on 127.0.0.1:PORT (default {DEFAULT_POSE_UDP_PORT}; 0 = ephemeral)")
    g.add_argument("--trajectory", help="offline: JSON-lines trajectory file")
    g.add_argument("--leg", choices=("straight", "curve"), help="offline: generated test leg")
    g.add_argument("--length-m", type=float, default=500.0)
    g.add_argument("--height-m", type=float, default=50.0)
    g.add_argument("--speed-m-s", type=float, default=8.0)
    g.add_argument("--heading-deg", type=float, default=0.0, help="initial heading (0 = north, clockwise)")
    g.add_argument("--turn-deg", type=float, default=90.0, help="curve: total heading change (+ = right)")
    g.add_argument("--start-x-m", type=float, default=0.0)
    g.add_argument("--start-y-m", type=float, default=0.0)
    g.add_argument("--start-t-s", type=float, default=10.0, help="leg start time on the autopilot time base")
    g.add_argument("--start-over", choices=BLOCK_KINDS,
                   help="centre the leg on the nearest block of this kind (overrides --start-x/y-m)")
    g.add_argument("--no-wobble", action="store_true", help="leg without attitude/height oscillations")
    g.add_argument("--write-trajectory", help="write the generated leg as JSON lines")
    g = p.add_argument_group("output")
    g.add_argument("--tcp-port", type=int, default=None,
                   help=f"frame stream on 127.0.0.1:PORT (live default {DEFAULT_TCP_PORT}; 0 = ephemeral)")
    g.add_argument("--out", help="write frames as PNG + timestamps.csv + camera.json into DIR")
    g.add_argument("--truth-out", help="write ground-truth poses keyed by frame seq (JSON lines)")
    g.add_argument("--png-compression", type=int, default=1)
    g.add_argument("--raw-tcp-port", type=int, default=None,
                   help="also serve the frames as a camera's raw byte stream (pixels only, no header: "
                        "GStreamer's tcpclientsrc ! rawvideoparse reads it; 0 = ephemeral)")
    g.add_argument("--raw-latency-ms", type=float, default=0.0,
                   help="send each raw frame this long after its shutter (a camera's delivery latency)")
    g.add_argument("--raw-stamp", action="store_true",
                   help="write each raw frame's exposure instant into its top 16 rows (timestrip.py)")
    g = p.add_argument_group("timing")
    g.add_argument("--rate-hz", type=float, default=20.0, help="frame rate (10-30 Hz typical; default 20)")
    g.add_argument("--max-frames", type=int, default=0, help="stop after N frames (0 = no limit)")
    g.add_argument("--duration-s", type=float, default=0.0, help="live: stop after S wall-clock seconds")
    g.add_argument("--realtime", action="store_true", help="offline: pace frames at wall-clock rate")
    g.add_argument("--wait-client-s", type=float, default=0.0,
                   help="offline streaming: wait up to S for a client before starting")
    g = p.add_argument_group("tools")
    g.add_argument("--benchmark", type=int, default=0, metavar="N", help="measure render rate over N frames and exit")
    g.add_argument("--describe-world", metavar="X0,Y0,X1,Y1", help="print the land-use blocks in a bbox and exit")
    g.add_argument("--region-at", metavar="X,Y", help="print the region class under a ground point and exit")
    g.add_argument("--prefetch-tilt-deg", type=float, default=40.0,
                   help="live: also prefetch the ground seen at any tilt up to this (0 = off; default 40)")
    g.add_argument("--max-new-tiles", type=int, default=1,
                   help="live: tiles generated at most for one frame, the rest shown as haze (0 = no limit)")
    g.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1)")
    g.add_argument("--log-level", default="INFO")
    return p


def emit(event: str, **kw: object) -> None:
    """Machine-readable event line on stdout."""
    print(json.dumps({"event": event, **kw}), flush=True)


class App:
    """Wires world, camera, sensor, renderer and outputs together from parsed arguments."""

    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        if not (1.0 <= a.rate_hz <= 120.0):
            raise SystemExit("--rate-hz must be within 1..120")
        if not (10.0 <= a.rate_hz <= 30.0):
            log.warning("--rate-hz %.1f is outside the intended 10-30 Hz", a.rate_hz)
        try:
            self.later_sun = sun_later(a.sun_azimuth_deg, a.sun_elevation_deg, a.sun_later_min)
        except ValueError as e:
            raise SystemExit(f"--sun-azimuth-deg / --sun-elevation-deg / --sun-later-min: {e}") from None
        if a.sun_change_at_s is not None and not (math.isfinite(a.sun_change_at_s) and a.sun_later_min != 0.0):
            raise SystemExit("--sun-change-at-s needs a finite time and a non-zero --sun-later-min")
        # With --sun-change-at-s the flight starts under the given sun and switches at that time.
        self.sun_change_pending = a.sun_change_at_s is not None
        sun_az, sun_el = (a.sun_azimuth_deg, a.sun_elevation_deg) if self.sun_change_pending else self.later_sun
        try:
            self.world = self.make_world(sun_az, sun_el)
            # The same world (seed, terrain) under the later sun, swapped in at the change; live,
            # the prefetch fills it from SUN_PREFETCH_LEAD_S before (offline it stays empty until
            # then and generates its tiles on demand, as the first world does: same frames).
            self.later_world = self.make_world(*self.later_sun) if self.sun_change_pending else None
        except ValueError as e:
            raise SystemExit(f"--relief-m: {e}") from None
        mr = [math.radians(v) for v in _floats(a.mount_rpy_deg, 3)]
        self.cam = CameraModel(a.width, a.height, a.hfov_deg, a.k1, a.k2, mount_rotation(*mr))
        sc = SensorConfig(enabled=not a.no_sensor, read_noise_dn=a.read_noise_dn, shot_noise_dn2_per_dn=a.shot_noise,
                          exposure_ms=a.exposure_ms, exposure_changes=not a.no_exposure_changes,
                          motion_blur=not a.no_motion_blur, optics_blur_px=a.optics_blur_px,
                          vignetting=a.vignetting, seed=a.seed)
        self.sensor = SensorModel(sc, a.width, a.height)
        if not (math.isfinite(a.vegetation_noise) and 0.0 <= a.vegetation_noise <= 0.5):
            raise SystemExit(f"--vegetation-noise {a.vegetation_noise}: must be within 0-0.5")
        self.renderer = Renderer(self.world, self.cam, self.sensor, self.render_options())
        self.stop = threading.Event()
        self.server: FrameServer | None = None
        self.raw_server: FrameServer | None = None
        self.truth: TextIO | None = None
        self.ts_file: TextIO | None = None
        self.seq = 0
        self.t_wall0 = time.monotonic()

    def render_options(self) -> RenderOptions:
        a = self.a
        return RenderOptions(max_range_m=a.max_range_m, parallax=a.parallax, vegetation_noise=a.vegetation_noise)

    # ---- outputs -------------------------------------------------------------------
    def open_outputs(self, stream_port: int | None) -> None:
        a = self.a
        if stream_port is not None:
            self.server = FrameServer(stream_port).start()
        if a.raw_tcp_port is not None:
            if not 0.0 <= a.raw_latency_ms <= 1000.0:
                raise SystemExit(f"--raw-latency-ms {a.raw_latency_ms}: must be within 0-1000")
            held = math.ceil(a.raw_latency_ms / 1000.0 * a.rate_hz) + 3
            self.raw_server = FrameServer(a.raw_tcp_port, queue_frames=held,
                                          delay_s=a.raw_latency_ms / 1000.0).start()
        if a.truth_out:
            d = os.path.dirname(os.path.abspath(a.truth_out))
            os.makedirs(d, exist_ok=True)
            self.truth = open(a.truth_out, "w", encoding="utf-8")
        if a.out:
            os.makedirs(a.out, exist_ok=True)
            self.ts_file = open(os.path.join(a.out, "timestamps.csv"), "w", encoding="utf-8")
            self.ts_file.write("seq,t_us,file\n")
            with open(os.path.join(a.out, "camera.json"), "w", encoding="utf-8") as f:
                json.dump(self.describe(), f, indent=2)

    def make_world(self, sun_azimuth_deg: float, sun_elevation_deg: float) -> World:
        a = self.a
        return World(WorldConfig(seed=a.seed, res_m_px=a.world_res_m, max_cached_tiles=a.cache_tiles,
                                 relief_m=a.relief_m, terrain_seed=a.terrain_seed,
                                 sun_azimuth_deg=sun_azimuth_deg, sun_elevation_deg=sun_elevation_deg))

    def change_sun_if_due(self, t_s: float) -> None:
        """At ``--sun-change-at-s``: the same world under the later sun from this frame on (the
        later world, with the tiles the live prefetch already painted for it, replaces the old
        one, whose tiles are dropped; the tile budget and the statistics carry over)."""
        if not self.sun_change_pending or t_s < self.a.sun_change_at_s:
            return
        self.sun_change_pending = False
        old, new = self.world, self.later_world
        assert new is not None
        new.max_new_tiles = old.max_new_tiles
        new.tiles_generated += old.tiles_generated
        new.gen_time_s += old.gen_time_s
        new.tiles_hazed += old.tiles_hazed
        self.world, self.later_world = new, None
        self.renderer = Renderer(self.world, self.cam, self.sensor, self.render_options())
        emit("sun_changed", t_s=round(t_s, 3), sun_azimuth_deg=round(self.later_sun[0], 3),
             sun_elevation_deg=round(self.later_sun[1], 3))
        log.info("sun moved %.0f min at t = %.2f s: azimuth %.1f, elevation %.1f deg", self.a.sun_later_min, t_s,
                 *self.later_sun)

    def describe(self) -> dict:
        """Static stream description (also written as camera.json)."""
        return {"format": "GRAY8" if not self.a.color else "BGR8", "rate_hz": self.a.rate_hz,
                "intrinsics": self.cam.intrinsics(), "seed": self.a.seed, "world_res_m_px": self.world.cfg.res_m_px,
                "relief_m": self.world.terrain.relief_m, "terrain_seed": self.world.terrain.seed,
                "sun_azimuth_deg": round(self.world.cfg.sun_azimuth_deg, 3),
                "sun_elevation_deg": round(self.world.cfg.sun_elevation_deg, 3),
                "sun_change_at_s": self.a.sun_change_at_s,
                "sun_later": [round(v, 3) for v in self.later_sun] if self.a.sun_change_at_s is not None else None,
                "timestamps": "t_us = exposure mid-time, µs on the autopilot boot time base",
                "files": "<seq:06d>.png, listed in timestamps.csv"}

    def close_outputs(self) -> None:
        for srv in (self.server, self.raw_server):
            if srv is not None:
                srv.close()
        for f in (self.truth, self.ts_file):
            if f is not None:
                f.close()

    def emit_frame(self, pose: Pose, fr: Frame, shutter_ns: int | None = None) -> None:
        """Send / write one rendered frame and its truth record; ``shutter_ns`` is the host's
        monotonic instant the frame was exposed (its rendering began), for the raw stream."""
        a = self.a
        seq = self.seq
        t_us = int(round(fr.t_s * 1e6))
        img = fr.bgr if (a.color and fr.bgr is not None) else fr.gray
        if self.server is not None:
            hdr = FrameHeader(t_us, seq, self.cam.width_px, self.cam.height_px,
                              PIXEL_BGR8 if img.ndim == 3 else PIXEL_GRAY8,
                              self.cam.fx_px, self.cam.fy_px, self.cam.cx_px, self.cam.cy_px, self.cam.k1, self.cam.k2,
                              int(round(fr.exposure_s * 1e6)))
            self.server.publish(hdr.pack() + np.ascontiguousarray(img).tobytes())
        if self.raw_server is not None:
            shutter_ns = shutter_ns or time.monotonic_ns()
            raw = timestrip.write(img, shutter_ns) if a.raw_stamp else img
            # Sent --raw-latency-ms after the shutter, however long the rendering took (a
            # camera's readout does not vary with the scene); later only if it took longer.
            self.raw_server.publish(np.ascontiguousarray(raw).tobytes(), since_ns=shutter_ns)
        if self.ts_file is not None:
            name = f"{seq:06d}.png"
            cv2.imwrite(os.path.join(a.out, name), img, [cv2.IMWRITE_PNG_COMPRESSION, a.png_compression])
            self.ts_file.write(f"{seq},{t_us},{name}\n")
        if self.truth is not None:
            rec = {"seq": seq, "t_us": t_us, "t_s": round(fr.t_s, 6)}
            rec.update({k: round(v, 9) for k, v in pose.to_dict().items() if k != "t_s"})
            rec.update({"ground_u_m": round(fr.ground_u_m, 4), "height_agl_m": round(pose.z_u_m - fr.ground_u_m, 4)})
            if fr.center_ground_m is not None:
                cx, cy = fr.center_ground_m
                rec.update({"center_x_e_m": round(cx, 4), "center_y_n_m": round(cy, 4),
                            "center_region": self.world.region_at(cx, cy).label})
            rec.update({"exposure_us": int(round(fr.exposure_s * 1e6)), "gain": round(fr.gain, 5),
                        "blur_px": [round(fr.blur_px[0], 3), round(fr.blur_px[1], 3)], "mip_level": fr.level})
            if a.sun_change_at_s is not None:  # which sun lit this frame
                rec["sun_azimuth_deg"] = round(self.world.cfg.sun_azimuth_deg, 3)
            self.truth.write(json.dumps(rec) + "\n")
            self.truth.flush()
        self.seq += 1

    def done(self) -> bool:
        a = self.a
        if self.stop.is_set():
            return True
        if a.max_frames and self.seq >= a.max_frames:
            return True
        return bool(a.duration_s and time.monotonic() - self.t_wall0 >= a.duration_s)

    def prefetch_worlds(self, t_s: float) -> list[World]:
        """The worlds the prefetch fills at ``t_s``: the current one, and within
        SUN_PREFETCH_LEAD_S before the sun change also the later-sun one."""
        if self.later_world is not None and t_s >= self.a.sun_change_at_s - SUN_PREFETCH_LEAD_S:
            return [self.world, self.later_world]
        return [self.world]

    def prefetch(self, pose: Pose, velocity_m_s: tuple[float, float], budget_s: float,
                 t_s: float | None = None) -> None:
        """Generate tiles the camera is about to need, in the idle time before the next frame
        ``t_s`` (default ``pose.t_s``) was rendered.

        In order, each with the time left: the footprint and its look-ahead, then the ground a
        tilt would show; before a sun change each in the current world, then in the later one
        (the current world's are mostly cached already, so the later one gets most of the time).
        """
        if budget_s < 0.01:
            return
        bb, _ = self.renderer.footprint(pose)
        vx, vy = velocity_m_s
        look = 3.0  # s ahead
        m = 0.25 * self.world.tile_m
        bb = (min(bb[0], bb[0] + vx * look) - m, min(bb[1], bb[1] + vy * look) - m,
              max(bb[2], bb[2] + vx * look) + m, max(bb[3], bb[3] + vy * look) + m)
        t_end = time.monotonic() + budget_s
        worlds = self.prefetch_worlds(pose.t_s if t_s is None else t_s)
        for w in worlds:
            w.prefetch(bb, t_end - time.monotonic())
        # then the ground a sudden tilt would show (a velocity reversal at a takeover)
        if self.a.prefetch_tilt_deg > 0:
            env = self.renderer.tilt_envelope(pose, self.a.prefetch_tilt_deg)
            for w in worlds:
                w.prefetch(env, t_end - time.monotonic())

    # ---- modes ---------------------------------------------------------------------
    def run_live(self) -> int:
        a = self.a
        # A real camera never stalls: a sudden tilt that needs many tiles shows the far ones
        # as haze for a frame or two instead of freezing the stream for a second.
        self.world.max_new_tiles = a.max_new_tiles if a.max_new_tiles > 0 else None
        port = DEFAULT_POSE_UDP_PORT if a.pose_udp_port is None else a.pose_udp_port
        buf = PoseBuffer()
        rx = UdpPoseReceiver(buf, port).start()
        self.open_outputs(DEFAULT_TCP_PORT if a.tcp_port is None else a.tcp_port)
        emit("listening", tcp_port=self.server.port if self.server else None, udp_port=rx.port,
             raw_tcp_port=self.raw_server.port if self.raw_server else None)
        log.info("live: poses on udp 127.0.0.1:%d, frames on tcp 127.0.0.1:%d at %.1f Hz", rx.port,
                 self.server.port if self.server else -1, a.rate_hz)
        period = 1.0 / a.rate_hz
        k: int | None = None
        gen = buf.generation
        skipped = 0
        last_stats = time.monotonic()
        n_stats = 0
        try:
            while not self.done():
                if k is None or buf.generation != gen:
                    gen = buf.generation
                    if not buf.wait_newer_than(None, 0.2):
                        continue
                    k = math.ceil(buf.newest_t() * a.rate_hz - 1e-9)
                t_frame = k / a.rate_hz
                if not buf.wait_newer_than(t_frame, 0.2):
                    continue
                if buf.generation != gen:
                    k = None
                    continue
                newest = buf.newest_t()
                if newest - t_frame > 0.5:  # fell behind the simulation: jump to the present
                    k_new = math.floor(newest * a.rate_hz + 1e-9)
                    skipped += k_new - k
                    k, t_frame = k_new, k_new / a.rate_hz
                t_start = time.monotonic()
                # The shutter is the frame's own instant on the host's clock, not the moment
                # this (possibly starved) process got round to rendering it.
                host_s = buf.host_time_of(t_frame)
                shutter_ns = int((t_start if host_s is None else min(host_s, t_start)) * 1e9)
                pose = buf.pose_at(t_frame)
                self.change_sun_if_due(t_frame)
                fr = self.renderer.render(pose, t_frame, pose_at=buf.pose_at, color=a.color)
                self.emit_frame(pose, fr, shutter_ns)
                k += 1
                p0 = buf.pose_at(t_frame - 0.5)
                vel = ((pose.x_e_m - p0.x_e_m) / 0.5, (pose.y_n_m - p0.y_n_m) / 0.5)
                self.prefetch(pose, vel, period - (time.monotonic() - t_start) - 0.005, t_frame)
                n_stats += 1
                if time.monotonic() - last_stats > 10.0:
                    dt = time.monotonic() - last_stats
                    log.info("live: %.1f frames/s, %d skipped, udp %s, tcp %s, world %s", n_stats / dt, skipped,
                             rx.stats, self.server.stats if self.server else {}, self.world.stats())
                    last_stats, n_stats = time.monotonic(), 0
        finally:
            rx.stop()
            self.close_outputs()
        emit("done", frames=self.seq, skipped=skipped, udp=rx.stats)
        return 0

    def trajectory(self) -> Trajectory:
        a = self.a
        if a.trajectory:
            return Trajectory.from_jsonl(a.trajectory)
        sx, sy = a.start_x_m, a.start_y_m
        if a.start_over:
            b = self.world.nearest_block(a.start_over, sx, sy)
            if b is None:
                raise SystemExit(f"no {a.start_over} block near ({sx}, {sy})")
            cx, cy = b["center_m"]
            h = math.radians(a.heading_deg)
            if a.leg == "straight":
                sx, sy = cx - 0.5 * a.length_m * math.sin(h), cy - 0.5 * a.length_m * math.cos(h)
            else:
                sx, sy = cx, cy
            log.info("leg over %s block %s: start (%.1f, %.1f)", a.start_over, b["interior_m"], sx, sy)
        tr = generate_leg(a.leg, a.length_m, a.height_m, a.speed_m_s, sx, sy, a.heading_deg, a.turn_deg,
                          a.start_t_s, 50.0, not a.no_wobble, a.seed)
        if a.write_trajectory:
            tr.to_jsonl(a.write_trajectory)
        return tr

    def run_offline(self) -> int:
        a = self.a
        tr = self.trajectory()
        if not (a.out or a.tcp_port is not None or a.raw_tcp_port is not None or a.truth_out):
            if a.write_trajectory:
                emit("done", frames=0, trajectory=a.write_trajectory, poses=len(tr))
                return 0
            raise SystemExit("offline mode needs --out DIR and/or --tcp-port and/or --truth-out")
        self.open_outputs(a.tcp_port)
        if self.server is not None or self.raw_server is not None:
            emit("listening", tcp_port=self.server.port if self.server else None, udp_port=None,
                 raw_tcp_port=self.raw_server.port if self.raw_server else None)
            waited = self.server or self.raw_server
            if a.wait_client_s > 0 and not waited.wait_client(a.wait_client_s):
                log.warning("no client after %.1f s; rendering anyway", a.wait_client_s)
        realtime = a.realtime or self.server is not None or self.raw_server is not None
        k0 = math.ceil(tr.t_start_s * a.rate_hz - 1e-9)
        k1 = math.floor(tr.t_end_s * a.rate_hz + 1e-9)
        wall0 = time.monotonic()
        try:
            for k in range(k0, k1 + 1):
                if self.done():
                    break
                t = k / a.rate_hz
                if realtime:
                    delay = wall0 + (k - k0) / a.rate_hz - time.monotonic()
                    if delay > 0:
                        self.stop.wait(delay)
                shutter_ns = time.monotonic_ns()
                pose = tr.pose_at(t)
                self.change_sun_if_due(t)
                self.emit_frame(pose, self.renderer.render(pose, t, pose_at=tr.pose_at, color=a.color), shutter_ns)
        finally:
            self.close_outputs()
        emit("done", frames=self.seq, out=a.out, truth=a.truth_out)
        return 0

    def run_benchmark(self) -> int:
        """Render N frames along a straight leg at --height-m; report fps and tile generation cost."""
        a = self.a
        n = a.benchmark
        tr = generate_leg("straight", max(1.0, a.speed_m_s * n / a.rate_hz), a.height_m, a.speed_m_s,
                          a.start_x_m, a.start_y_m, a.heading_deg, t0_s=a.start_t_s, seed=a.seed)
        times = [tr.t_start_s + i / a.rate_hz for i in range(n)]

        def run(fn: Callable[[float], object]) -> float:
            t0 = time.perf_counter()
            for t in times:
                fn(t)
            return time.perf_counter() - t0

        cold = run(lambda t: self.renderer.render(tr.pose_at(t), t, pose_at=tr.pose_at))
        st = self.world.stats()
        warm = run(lambda t: self.renderer.render(tr.pose_at(t), t, pose_at=tr.pose_at, color=a.color))
        ideal = run(lambda t: self.renderer.ideal(tr.pose_at(t)))
        res = {"frames": n, "size": f"{a.width}x{a.height}", "height_m": a.height_m, "speed_m_s": a.speed_m_s,
               "relief_m": a.relief_m,
               "fps_cold_incl_tile_generation": round(n / cold, 1), "fps_warm_full_pipeline": round(n / warm, 1),
               "fps_warm_ideal_warp_only": round(n / ideal, 1), "ms_per_frame_warm": round(1e3 * warm / n, 2),
               "tiles_generated": st["tiles_generated"], "tile_gen_ms_mean": round(st["tile_gen_ms_mean"], 1),
               "opencv_threads": cv2.getNumThreads()}
        emit("benchmark", **res)
        return 0


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, a.log_level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cv2.setNumThreads(max(1, a.threads))
    if a.trajectory and a.leg:
        raise SystemExit("--trajectory and --leg are exclusive")
    if (a.trajectory or a.leg) and a.pose_udp_port is not None:
        raise SystemExit("--pose-udp-port is the live source; it cannot be combined with --trajectory/--leg")
    app = App(a)
    if a.region_at:
        x, y = _floats(a.region_at, 2)
        emit("region", x_e_m=x, y_n_m=y, region=app.world.region_at(x, y).label)
        return 0
    if a.describe_world:
        bb = _floats(a.describe_world, 4)
        emit("world", seed=a.seed, blocks=app.world.blocks_in(tuple(bb)))
        return 0
    if a.benchmark:
        return app.run_benchmark()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: stopping", signum)
        app.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if a.trajectory or a.leg:
        return app.run_offline()
    return app.run_live()


__all__ = ["main", "build_parser", "App", "Region"]
