"""The ``slot-companion`` command line.

Exit codes: 0 success, 1 a run or check failed, 2 bad input (configuration, arguments).
Operator-facing errors are one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

from . import __version__
from .config import Config, ConfigError, load_config, sitl_config_files

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", action="append", default=[], metavar="FILE",
        help="YAML overlay on the packaged defaults; repeat to stack (applied in order)",
    )
    parser.add_argument(
        "--set", action="append", default=[], dest="overrides", metavar="KEY.PATH=VALUE",
        help="override one parameter, e.g. --set ot_mpc.w_p=0 (applied after all --config files)",
    )


def config_from_args(args: argparse.Namespace) -> Config:
    """The configuration named by ``--config`` and ``--set``."""
    return load_config(args.config, args.overrides)


def cmd_check_config(args: argparse.Namespace) -> int:
    status = EXIT_OK
    for path in args.files:
        try:
            load_config([path])
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = EXIT_BAD_INPUT
        else:
            print(f"{path}: ok")
    return status


def _bench_args(parser: argparse.ArgumentParser) -> None:
    _add_config_args(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--only", action="append", metavar="ENTRY", help="run only this entry (repeatable)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the benchmark's random inputs")


def cmd_bench(args: argparse.Namespace) -> int:
    from .evaluation import bench

    config = config_from_args(args)
    sitl_config = load_config(sitl_config_files(args.config), args.overrides)  # the entries that fly the SITL
    try:
        result = bench.run(config, args.only, seed=args.seed, sitl_config=sitl_config)
    except KeyError as exc:
        print(f"error: {exc.args[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        print(json.dumps(result))
    else:
        for name, entry in result.items():
            print(f"{name:14s} " + "  ".join(f"{k}={v}" for k, v in entry.items()))
    return EXIT_FAILED if any("error" in e for e in result.values()) else EXIT_OK


def _eval_args(parser: argparse.ArgumentParser) -> None:
    from .evaluation.eval_cli import add_eval_args

    add_eval_args(parser, _add_config_args)


def cmd_eval(args: argparse.Namespace) -> int:
    from .evaluation.eval_cli import cmd_eval as run_eval

    return run_eval(args, "slot-companion " + " ".join(sys.argv[1:]))


def _plot_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="a flight log (JSON Lines) of `run` or `fly`")
    parser.add_argument("--ground-truth", metavar="FILE", help="the SITL's ground-truth log of the same flight")
    parser.add_argument("--out", metavar="DIR", help="where the PNG goes [the log's directory]")


def cmd_plot(args: argparse.Namespace) -> int:
    from .evaluation.plots import plot_flight_command

    return plot_flight_command(args.log, args.ground_truth, args.out)


def _run_args(parser: argparse.ArgumentParser) -> None:
    _add_config_args(parser)
    parser.add_argument("--url", default=None, help="MAVLink URL, e.g. udpin:0.0.0.0:14540 [mavlink.url]")
    parser.add_argument(
        "--camera", default="sitl://127.0.0.1:5600", metavar="URL",
        help="frame source: sitl://HOST:PORT, sitl+unix:///path, device:N, folder:///path, a stream URL, or none",
    )  # fmt: skip
    parser.add_argument(
        "--start-mode", choices=("pilot", "auto"), default=None,
        help="pilot: fly only after the pilot armed, took off and selected OFFBOARD; auto: arm, take off, "
             "track and land by itself (SITL and tests only) [runtime.start_mode: pilot]",
    )  # fmt: skip
    parser.add_argument("--duration", type=float, default=60.0,
                        help="auto: s in OFFBOARD before landing; 0 = until stopped (pilot: until stopped)")
    parser.add_argument("--log-dir", default=None, help="flight-log directory [runtime.log_dir]")
    parser.add_argument("--seed", type=int, default=0, help="seed of the planners' random sampling")


def cmd_run(args: argparse.Namespace) -> int:
    from .runtime.service import run_command

    return run_command(config_from_args(args), args)


def _fly_args(parser: argparse.ArgumentParser) -> None:
    _add_config_args(parser)
    parser.add_argument("--scenario", default="ellipse", help="SITL scenario name or YAML path [ellipse]")
    parser.add_argument("--duration", type=float, default=20.0, help="s of tracking in OFFBOARD [20]")
    parser.add_argument("--seed", type=int, default=None, help="seed of the SITL noise and planners [scenario's]")
    parser.add_argument("--log-dir", default=None, help="flight and ground-truth log directory [runtime.log_dir]")
    parser.add_argument("--fault", action="append", default=None, metavar="SPEC",
                        help="a SITL fault KIND@T[+DURATION][:KEY=VALUE,...] on the SITL's clock, e.g. "
                             "imu_dropout@8+2 (repeatable; docs/sitl.md) [none]")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def cmd_fly(args: argparse.Namespace) -> int:
    """The SITL mission, flown with the SITL's calibrated sensor model beneath ``--config`` (as ``eval``)."""
    from .evaluation.sitl_mission import fly_command

    return fly_command(load_config(sitl_config_files(args.config), args.overrides), args)


#: subcommand -> (help, argument adder, handler); later modules add theirs here.
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[..., int]]] = {
    "check-config": (
        "validate YAML files (each as an overlay on the defaults); exit 2 on the first error in each",
        lambda p: p.add_argument("files", nargs="+", metavar="FILE"),
        cmd_check_config,
    ),
    "bench": (
        "time the numeric cores on this machine",
        _bench_args,
        cmd_bench,
    ),
    "run": (
        "the companion service (what systemd runs): in pilot mode, track once the pilot selects OFFBOARD",
        _run_args,
        cmd_run,
    ),
    "fly": (
        "the SITL mission: start the bundled SITL, fly the companion against it, summarise both logs",
        _fly_args,
        cmd_fly,
    ),
    "eval": (
        "lockstep experiments (simulated clock): run one cell, table1, table2, sweep, calibrate",
        _eval_args,
        cmd_eval,
    ),
    "plot": (
        "draw a flown mission from its flight log: trajectories, tr(P), distance band, object in view, cycle times",
        _plot_args,
        cmd_plot,
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slot-companion",
        description="SLOT-MPC offboard companion: object tracking + self-localization MPC over MAVLink.",
    )
    parser.add_argument("--version", action="version", version=f"slot-companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_args, handler) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_args(p)
        p.set_defaults(handler=handler)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.handler(args)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
