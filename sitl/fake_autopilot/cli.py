"""Command line and real-time loop of the fake autopilot.

One loop merges every input: received MAVLink, the wall clock (physics steps), signals. Physics
runs at the scenario's ``physics_hz`` in simulation time, which tracks ``time.monotonic()``.
SIGTERM and SIGINT end the loop cleanly (exit 0); a dead link exits 1; a bad scenario or option
exits 2.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import select
import signal
import sys
import time
from pathlib import Path
from dataclasses import replace
from typing import Optional, Sequence

from .core import LINK_COMPANION, LINK_GCS, FakeAutopilot
from .geo import LatLonAlt
from .link import MavlinkLink, TruthSinks, check_mavlink_url, parse_host_port
from .scenario import ScenarioError, default_scenario, load_scenario
from .terrain_link import Rangefinder, Terrain

log = logging.getLogger("fake_autopilot")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fake_autopilot.py",
        description="Fake PX4 / ArduPilot multicopter speaking MAVLink 2, for Homeward SITL tests.",
    )
    p.add_argument("--flavour", required=True, choices=("px4", "ardupilot"), help="autopilot to imitate")
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14540",
                   help="pymavlink connection string (udpout:HOST:PORT, udpin:HOST:PORT, tcp:...); "
                        "default %(default)s")
    p.add_argument("--gcs-mavlink", metavar="URL",
                   help="a second, ground-station link (pymavlink connection string): messages are routed "
                        "between it and --mavlink as ArduPilot and PX4 route them; HEARTBEAT and STATUSTEXT "
                        "are sent on both")
    p.add_argument("--scenario", metavar="FILE.json", help="scenario file (default: built-in scenario)")
    p.add_argument("--truth-log", metavar="FILE.jsonl", help="write ground truth as JSON lines")
    p.add_argument("--truth-log-hz", type=float, default=20.0, help="truth log rate (default %(default)s)")
    p.add_argument("--truth-udp", metavar="HOST:PORT", help="send ground truth as JSON datagrams")
    p.add_argument("--truth-udp-hz", type=float, default=50.0, help="truth datagram rate (default %(default)s)")
    p.add_argument("--home-lat", type=float, help="override the scenario's home latitude (deg)")
    p.add_argument("--home-lon", type=float, help="override the scenario's home longitude (deg)")
    p.add_argument("--home-alt", type=float, help="override the scenario's home altitude AMSL (m)")
    p.add_argument("--seed", type=int, default=0, help="RNG seed (wind gusts, sensor noise); default 0")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--compid", type=int, default=1, help="MAVLink component id (default 1)")
    p.add_argument("--duration-s", type=float, help="exit after this many seconds (default: run until SIGTERM)")
    p.add_argument("--announce-modes", action="store_true",
                   help="send an INFO STATUSTEXT on every mode change (real autopilots do not)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing: 64 hex digits, or a passphrase (key = its SHA-256), as the daemon reads it")
    p.add_argument("--relief-m", type=float, default=0.0,
                   help="terrain relief of the world (sitl/terrain.py), as the camera renderer's --relief-m")
    p.add_argument("--terrain-seed", type=int, default=1,
                   help="seed of the relief: the camera renderer's --terrain-seed, or its --seed (default 1)")
    p.add_argument("--rangefinder", action="store_true",
                   help="fit a downward rangefinder: DISTANCE_SENSOR (PITCH_270, cm) to the terrain")
    p.add_argument("--rangefinder-range-m", default="0.2,100",
                   help="rangefinder MIN,MAX distance in m (default %(default)s)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        check_mavlink_url(args.mavlink)
        if args.gcs_mavlink:
            check_mavlink_url(args.gcs_mavlink)
        udp_addr = parse_host_port(args.truth_udp) if args.truth_udp else None
        for name in ("truth_log_hz", "truth_udp_hz"):
            if getattr(args, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')}: must be > 0")
        if not 1 <= args.sysid <= 255 or not 1 <= args.compid <= 255:
            raise ValueError("--sysid/--compid: must be within 1..255")
        scenario = load_scenario(args.scenario) if args.scenario else default_scenario()
        h = scenario.home
        if args.home_lat is not None or args.home_lon is not None or args.home_alt is not None:
            scenario = replace(
                scenario,
                home=LatLonAlt(
                    h.lat_deg if args.home_lat is None else args.home_lat,
                    h.lon_deg if args.home_lon is None else args.home_lon,
                    h.alt_m if args.home_alt is None else args.home_alt,
                ),
            )
        terrain = Terrain(args.terrain_seed, args.relief_m)
        rangefinder = None
        if args.rangefinder:
            lo, hi = (float(v) for v in args.rangefinder_range_m.split(","))
            rangefinder = Rangefinder(lo, hi)
        ap = FakeAutopilot(args.flavour, scenario, seed=args.seed, sysid=args.sysid, compid=args.compid,
                           announce_modes=args.announce_modes, terrain=terrain, rangefinder=rangefinder)
    except ScenarioError as exc:
        print(f"fake_autopilot: {exc}", file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:
        print(f"fake_autopilot: {exc}", file=sys.stderr)
        return 2

    stop = {"flag": False}

    def _on_signal(signum: int, _frame: object) -> None:
        stop["flag"] = True
        log.info("signal %d: stopping", signum)

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)

    try:
        key = None
        if args.signing_key:
            text = Path(args.signing_key).read_text().strip()
            key = bytes.fromhex(text) if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text) \
                else hashlib.sha256(text.encode()).digest()
        link = MavlinkLink(args.mavlink, args.sysid, args.compid, signing_key=key)
    except OSError as exc:
        print(f"fake_autopilot: --mavlink {args.mavlink}: {exc}", file=sys.stderr)
        return 1
    gcs = None
    if args.gcs_mavlink:
        try:
            gcs = MavlinkLink(args.gcs_mavlink, args.sysid, args.compid, signing_key=key)
        except OSError as exc:
            print(f"fake_autopilot: --gcs-mavlink {args.gcs_mavlink}: {exc}", file=sys.stderr)
            link.close()
            return 1
        ap.gcs_link = True
    try:
        sinks = TruthSinks(args.truth_log, args.truth_log_hz, udp_addr, args.truth_udp_hz)
    except OSError as exc:
        print(f"fake_autopilot: --truth-log {args.truth_log}: {exc}", file=sys.stderr)
        link.close()
        if gcs is not None:
            gcs.close()
        return 2
    log.info(
        "fake %s autopilot: mavlink=%s sysid=%d compid=%d scenario=%s home=%.7f,%.7f,%.1f",
        args.flavour, args.mavlink, args.sysid, args.compid, args.scenario or "built-in",
        scenario.home.lat_deg, scenario.home.lon_deg, scenario.home.alt_m,
    )
    rc = 0
    try:
        rc = _run(ap, link, sinks, args.duration_s, stop, gcs)
    finally:
        sinks.close()
        link.close()
        if gcs is not None:
            gcs.close()
    log.info("fake autopilot stopped (rc=%d)", rc)
    return rc


def _run(ap: FakeAutopilot, link: MavlinkLink, sinks: TruthSinks, duration_s: Optional[float], stop: dict,
         gcs: Optional[MavlinkLink] = None) -> int:
    t0 = time.monotonic()
    fds = [f for f in (link.fileno(), gcs.fileno() if gcs is not None else None) if f is not None]
    fd = fds[0] if fds else None
    while not stop["flag"]:
        now_s = time.monotonic() - t0
        if duration_s is not None and now_s >= duration_s:
            break
        try:
            for msg in link.receive():
                ap.handle(msg, LINK_COMPANION)
            if gcs is not None:
                for msg in gcs.receive():
                    ap.handle(msg, LINK_GCS)
            link.send(ap.advance(now_s))
            if gcs is not None:
                gcs.send(ap.take_gcs())
        except OSError as exc:
            log.error("MAVLink link failed: %s", exc)
            return 1
        if sinks.active:
            sinks.maybe_emit(ap.t_s, ap.truth_record)
        wait_s = max(0.0, min(ap.dt_s, (ap.t_s + ap.dt_s) - (time.monotonic() - t0)))
        if fd is not None:
            try:
                select.select(fds, [], [], wait_s)
            except (OSError, ValueError):
                time.sleep(wait_s)
        else:
            time.sleep(wait_s)
    return 0
