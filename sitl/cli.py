"""``slot-sitl`` / ``python -m sitl``: run the bundled SITL in real time.

Exit codes: 0 ok (duration reached or stopped by Ctrl-C / SIGTERM), 1 run failed, 2 bad input.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from sitl import __version__

log = logging.getLogger("sitl")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="slot-sitl",
        description="Bundled SITL: quadrotor + gimbal, PX4-like autopilot over MAVLink, moving object, RGB-D camera.",
    )
    p.add_argument("--version", action="version", version=f"slot-sitl {__version__}")
    p.add_argument("--scenario", default="ellipse", help="bundled scenario name or YAML path [ellipse]; 'none' = empty")
    p.add_argument(
        "--airframe", default=None,
        help="airframe YAML path or bundled name: default, hover_plus10 (hovers at thrust 0.495) [default]",
    )  # fmt: skip
    p.add_argument("--companion-port", type=int, default=14540, help="UDP port the companion listens on [14540]")
    p.add_argument("--gcs-port", type=int, default=14550, help="UDP port a ground station listens on [14550]; 0 = off")
    p.add_argument("--host", default="127.0.0.1", help="host of the companion and ground station [127.0.0.1]")
    p.add_argument(
        "--mavlink", action="append", default=None, metavar="URL",
        help="extra MAVLink endpoint udpout:HOST:PORT or udpin:HOST:PORT (repeatable)",
    )  # fmt: skip
    p.add_argument("--camera-port", type=int, default=5600, help="TCP port of the camera server [5600]")
    p.add_argument("--camera-unix", default=None, metavar="PATH", help="serve the camera on a Unix socket instead")
    p.add_argument("--no-camera", action="store_true", help="do not render or serve camera frames")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall-clock second [1.0]")
    p.add_argument("--duration", type=float, default=None, help="s of simulated time [the scenario's duration]")
    p.add_argument("--log", type=Path, default=None, help="ground-truth JSON Lines file [none]")
    p.add_argument("--log-rate", type=float, default=50.0, help="ground-truth samples per simulated second [50]")
    p.add_argument("--seed", type=int, default=None, help="seed of IMU and camera noise [the scenario's seed]")
    p.add_argument(
        "--fault", action="append", default=None, metavar="SPEC",
        help="timed fault KIND@T[+DURATION][:KEY=VALUE,...] on the simulated clock, e.g. link_drop@20+2 "
        "(repeatable; kinds and parameters in docs/sitl.md) [none]",
    )  # fmt: skip
    p.add_argument(
        "--signing-key-file", default=None, metavar="PATH",
        help="MAVLink 2 signing: sign everything sent and accept only messages signed with this key (a file of "
        "64 hex digits, readable by its owner only: the format of the companion's mavlink.signing_key_file) [off]",
    )  # fmt: skip
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from sitl.airframe import AirframeError
    from sitl.runner import RunnerOptions, SitlRunner

    endpoints = [f"udpout:{args.host}:{args.companion_port}"]
    if args.gcs_port:
        endpoints.append(f"udpout:{args.host}:{args.gcs_port}")
    endpoints += args.mavlink or []
    bad = [
        (args.speed > 0, "--speed must be > 0"),
        (args.duration is None or args.duration > 0, "--duration must be > 0"),
        (args.log_rate >= 0, "--log-rate must be >= 0"),
        (all(0 < p < 65536 for p in (args.companion_port, args.camera_port)), "ports must be in 1..65535"),
        (0 <= args.gcs_port < 65536, "--gcs-port must be in 0..65535"),
    ]
    for ok, msg in bad:
        if not ok:
            print(f"slot-sitl: {msg}", file=sys.stderr)
            return 2
    from sitl.faults import FaultError, parse_fault_spec
    from sitl.mavlink_server import SigningKeyError, load_signing_key

    signing_key = None
    if args.signing_key_file:
        try:
            signing_key = load_signing_key(args.signing_key_file)
        except SigningKeyError as e:
            print(f"slot-sitl: {e}", file=sys.stderr)
            return 2

    try:
        faults = tuple(parse_fault_spec(spec) for spec in args.fault or [])
    except FaultError as e:
        print(f"slot-sitl: {e}", file=sys.stderr)
        return 2
    opts = RunnerOptions(
        scenario=None if args.scenario.lower() == "none" else args.scenario,
        airframe=args.airframe,
        endpoints=tuple(endpoints),
        speed=args.speed,
        duration_s=args.duration,
        log_path=args.log,
        log_rate_hz=args.log_rate,
        seed=args.seed,
        camera=not args.no_camera,
        camera_port=args.camera_port,
        camera_unix_path=args.camera_unix,
        faults=faults,
        signing_key=signing_key,
    )
    try:
        runner = SitlRunner(opts)
    except (AirframeError, ValueError) as e:  # ScenarioError is a ValueError
        print(f"slot-sitl: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"slot-sitl: cannot open a socket or file: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def _stop(signum, _frame) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        log.info(
            "SITL up: scenario %s, MAVLink %s, camera %s, speed %.2gx",
            runner.scenario.name if runner.scenario else "none", ", ".join(endpoints),
            f"port {runner.camera_server.port}" if runner.camera_server else "off", args.speed,
        )  # fmt: skip
        status = runner.run(stop)
        v = runner.vehicle
        log.info("%s at t = %.2f s (%d frames, %d overruns)", status.value, v.t_s, runner.frames, runner.overruns)
        c = runner.mavlink.stats.counts
        log.info("MAVLink: %d messages handled, %d malformed, %d foreign datagrams; refused: %d bad values, "
                 "%d not for us, %d own or zero id, %d unsupported setpoints", c["messages"], c["malformed"],
                 c["foreign_datagrams"], c["bad_values"], c["not_for_us"], c["own_or_zero_id"],
                 c["unsupported_setpoints"])  # fmt: skip
        if runner.mavlink.signing is not None:
            log.info("MAVLink signing: %d signed messages accepted; %d refused (unsigned %d, wrong key %d, replay %d)",
                     c["signed_messages"], c["bad_signature"], c["signature_unsigned"], c["signature_wrong_key"],
                     c["signature_replay"])  # fmt: skip
        return 0
    except Exception as e:  # an unexpected failure: one line for the operator, details with -v
        log.debug("run failed", exc_info=True)
        print(f"slot-sitl: run failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    finally:
        runner.close()
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
