"""``slot-companion eval``: lockstep experiments from the command line.

Subcommands: ``run`` (one cell), ``table1`` and ``table2`` (the paper's protocol,
``evaluation.experiments``), ``sweep`` (a parameter study), ``calibrate`` (the detector's e_rho,
e_beta). Every SITL flight here applies the calibrated SITL sensor model
(``slot_companion/config/sitl_sensor.yaml``) beneath the user's ``--config`` files.
Exit codes: 0 done (run: the flight completed), 1 a run did not complete, 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

from ..config import ConfigError, load_config, sitl_config_files
from . import experiments as ex

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return x


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {n}")
    return n


def split_values(text: str) -> list[str]:
    """``"a=1,2,[3,4]"`` value part -> ["1", "2", "[3,4]"]: commas outside brackets separate values."""
    out, depth, cur = [], 0, ""
    for ch in text:
        depth += ch in "[{("
        depth -= ch in "]})"
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    out.append(cur)
    return [v.strip() for v in out]


def _common(p: argparse.ArgumentParser, add_config, multi: bool) -> None:
    add_config(p)
    p.add_argument("--duration", type=_positive, default=ex.DEFAULT_DURATION_S, metavar="S",
                   help=f"simulated seconds per cell [{ex.DEFAULT_DURATION_S:.0f}]")  # fmt: skip
    p.add_argument("--json", action="store_true", help='print one JSON object {"rows": [...]}')
    p.add_argument("--out", metavar="DIR", help="write the table (Markdown, JSON), figures and trajectories here")
    p.add_argument("--max-wall", type=_positive, default=None, metavar="S",
                   help="end a cell as 'timeout' after this many wall-clock seconds")  # fmt: skip
    if multi:
        p.add_argument("--seeds", type=_count, default=1, metavar="K", help="seeds 0..K-1 per cell; rows hold means")
        p.add_argument("--jobs", type=_count, default=None, metavar="N", help="worker processes [the core count]")
        p.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the cells on this Dask distributed scheduler (extra: slot-companion[dask])")
        p.add_argument("--no-progress", action="store_true", help="no progress display")


def add_eval_args(parser: argparse.ArgumentParser, add_config) -> None:
    """The ``eval`` subcommands; ``add_config`` adds ``--config`` / ``--set``."""
    sub = parser.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")
    run = sub.add_parser("run", help="fly one cell: a scenario with a high and a low level")
    _common(run, add_config, multi=False)
    run.add_argument("--scenario", required=True, help="bundled scenario name (e.g. lab_ellipse) or a scenario file")
    run.add_argument("--high", choices=sorted(ex.HIGH_LEVELS), default="ot_mpc", help="high level [ot_mpc]")
    run.add_argument("--low", choices=ex.LOW_LEVELS, default="sl_mpc", help="low level [sl_mpc]")
    run.add_argument("--seed", type=int, default=0, help="seed of the vehicle, camera and planner randomness")
    run.add_argument("--state-source", choices=("autopilot", "vision"), default=None,
                     help="the state flown on [runtime.state_source]")  # fmt: skip
    run.add_argument("--log", metavar="FILE", help="write the time series as JSON Lines")
    run.add_argument("--video", metavar="FILE", help="write the camera view with overlays as MP4")
    for name, text in (("table1", "Table I: OT-MPC vs naive chasing, PAMPC low level, station / line / ellipse"),
                       ("table2", "Table II: SL-MPC vs PAMPC localization in scenarios 1-3")):  # fmt: skip
        p = sub.add_parser(name, help=text, description=text)
        _common(p, add_config, multi=True)
        p.add_argument("--readme", metavar="FILE",
                       help=f"also put the table between <!-- eval {name} --> and <!-- /eval {name} --> in FILE")
        if name == "table2":
            p.add_argument("--state-source", choices=("autopilot", "vision"), default="vision",
                           help="vision: fly on the visual estimate (GPS-denied); autopilot: isolate the planners")
    sw = sub.add_parser("sweep", help="every combination of --vary KEY=V1,V2,... on one scenario: one table")
    _common(sw, add_config, multi=True)
    sw.add_argument("--scenario", required=True)
    sw.add_argument("--vary", action="append", required=True, metavar="KEY=V1,V2,...",
                    help="a parameter and its values (repeat for a grid)")  # fmt: skip
    sw.add_argument("--high", choices=sorted(ex.HIGH_LEVELS), default="ot_mpc")
    sw.add_argument("--low", choices=ex.LOW_LEVELS, default="sl_mpc")
    sw.add_argument("--state-source", choices=("autopilot", "vision"), default=None)
    cal = sub.add_parser("calibrate", help="measure the detector's e_rho, e_beta on SITL views; write an overlay")
    add_config(cal)
    cal.add_argument("--scenario", required=True)
    cal.add_argument("--seeds", type=_count, default=3, metavar="K", help="render seeds [3]")
    cal.add_argument("--views", type=_count, default=300, metavar="N", help="views per seed [300]")
    cal.add_argument("--out", metavar="FILE", help="write the YAML overlay here")
    cal.add_argument("--json", action="store_true")


def _err(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _config_files(args) -> tuple[str, ...]:
    return tuple(sitl_config_files(args.config))


def cmd_eval(args, command_line: str) -> int:
    """Dispatch ``eval SUBCOMMAND``."""
    from sitl.scenario import ScenarioError, load_scenario

    if args.eval_command is None:
        return _err("eval needs a subcommand: run, table1, table2, sweep or calibrate (see eval --help)")
    try:
        for name in _scenarios(args):
            load_scenario(name)
        if args.eval_command == "calibrate":
            return _calibrate(args, command_line)
        load_config(_config_files(args), args.overrides)  # bad configuration: exit 2 before anything runs
        cells = _cells(args)
    except ScenarioError as exc:
        return _err(str(exc))
    except ValueError as exc:
        return _err(str(exc))
    from .executors import ExecutorError

    try:
        return _run_cells(args, cells, command_line)
    except ExecutorError as exc:
        return _err(str(exc))
    except OSError as exc:
        return _err(f"cannot write: {exc}")


def _scenarios(args) -> list[str]:
    if args.eval_command in ("run", "sweep", "calibrate"):
        return [args.scenario]
    return ["lab_station", "lab_line", "lab_ellipse"]


def _cells(args) -> list[ex.Cell]:
    c = args.eval_command
    if c == "run":
        return [ex.Cell(args.scenario, args.high, args.low, args.seed, args.duration, args.state_source,
                        label=Path(args.scenario).stem)]  # fmt: skip
    if c == "table1":
        return ex.table1_cells(args.seeds, args.duration)
    if c == "table2":
        return ex.table2_cells(args.seeds, args.duration, args.state_source)
    grid = {}
    for item in args.vary:
        key, sep, values = item.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise ValueError(f"--vary {item!r}: expected KEY.PATH=V1,V2,...")
        grid[key.strip()] = split_values(values)
    for key, values in grid.items():  # every value must make a valid configuration
        for v in values:
            try:
                load_config(_config_files(args), [*args.overrides, f"{key}={v}"])
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
    return ex.sweep_cells(args.scenario, args.high, args.low, grid, args.seeds, args.duration, args.state_source)


def _run_cells(args, cells: list[ex.Cell], command_line: str) -> int:
    from .executors import make_executor, run_all

    c = args.eval_command
    out = Path(args.out) if args.out else None
    snaps = (12.0, 24.0, 36.0) if c == "table2" and out is not None else ()
    jobs = ex.jobs_for(cells, _config_files(args), args.overrides, None if out is None else str(out), snaps,
                       args.max_wall)  # fmt: skip
    if c == "run":
        job = jobs[0]
        job = replace(job, video=args.video, log=args.log)
        rows = [ex.run_cell(job)]
        table = rows
    else:
        executor = make_executor(args.jobs, args.scheduler)
        try:
            rows = run_all(ex.run_cell, jobs, executor, progress=not args.no_progress and not args.json,
                           title=f"eval {c}")  # fmt: skip
        finally:
            executor.close()
        table = ex.aggregate(rows)
        if c == "table1":
            table = ex.with_ratios(table)
    if out is not None:
        from .plots import make_figures
        from .report import write_table

        figs = make_figures(c, rows, out)
        written = write_table(out, c if c != "run" else "run", table, command_line, figs)
        if not args.json:
            print(f"wrote {', '.join(written)} and {len(figs)} figures", file=sys.stderr)
    if getattr(args, "readme", None):
        from .report import MARKDOWN, splice_into

        if not splice_into(Path(args.readme), c, MARKDOWN[c](table), command_line):
            print(f"warning: no <!-- eval {c} --> block in {args.readme}: not changed", file=sys.stderr)
    if args.json:
        print(json.dumps({"rows": table}))
    else:
        from .report import MARKDOWN

        print(MARKDOWN[c](table))
    if c == "run":
        return EXIT_OK if rows[0]["exit_status"] == "completed" else EXIT_FAILED
    return EXIT_OK


def _calibrate(args, command_line: str) -> int:
    from .calibrate import calibrate

    config = load_config(list(args.config), args.overrides)  # the detector's settings, not a sensor overlay
    cal = calibrate(config, args.scenario, args.seeds, args.views)
    if args.out:
        try:
            Path(args.out).write_text(cal.overlay_yaml(command_line))
        except OSError as exc:
            return _err(f"cannot write {args.out}: {exc}")
    if args.json:
        print(json.dumps(cal.as_dict()))
    else:
        lo, hi = cal.nees_band
        print(f"{cal.scenario}: e_rho {cal.e_rho:.4g}, e_beta {cal.e_beta:.4g} from {cal.n_fit} views "
              f"({cal.misses} misses); detector alone e_rho {cal.detector_only['e_rho']:.4g}, e_beta "
              f"{cal.detector_only['e_beta']:.4g}")  # fmt: skip
        ok = "in" if lo <= cal.nees_mean <= hi else "OUTSIDE"
        print(f"NEES check on {cal.n_check} other views: mean {cal.nees_mean:.2f} ({ok} the 95 % band "
              f"{lo:.2f}-{hi:.2f}; 3 is ideal); by range {cal.nees_by_range}")  # fmt: skip
        if args.out:
            print(f"wrote {args.out}")
    return EXIT_OK
