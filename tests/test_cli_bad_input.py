"""Every command and option with bad input, as a new user would type it: exit 2, one line on stderr
naming what is wrong, never a traceback, and nothing started (each case returns within seconds)."""

from __future__ import annotations

import pytest

from slot_companion.cli import COMMANDS, main

BAD_CONFIG = ["--config", "/nonexistent/overlay.yaml"]
BAD_SET = ["--set", "ot_mpc.w_p=-1"]
UNKNOWN_KEY = ["--set", "ot_mpc.no_such_key=1"]

CASES = [
    # (argv, words the one-line error must contain)
    (["check-config", "/etc/passwd"], ["/etc/passwd"]),
    (["bench", "--only", "no_such_entry"], ["no_such_entry"]),
    (["bench", *BAD_SET], ["w_p"]),
    (["run", "--url", "bogus://x"], ["bogus"]),
    (["run", "--url", "udpin:0.0.0.0:14540", "--camera", "bogus://x"], ["bogus"]),
    (["run", "--duration", "-1"], ["duration"]),
    (["run", *BAD_CONFIG], ["/nonexistent/overlay.yaml"]),
    (["run", *UNKNOWN_KEY], ["no_such_key"]),
    (["fly", "--scenario", "nonexistent"], ["nonexistent"]),
    (["fly", "--scenario", "/etc/passwd"], ["passwd"]),
    (["fly", "--duration", "0"], ["duration"]),
    (["fly", "--fault", "imu_dropout@x+2"], ["imu_dropout@x+2", "t_s"]),
    (["fly", "--fault", "camera_stall@5+3", "--fault", "camera_stall@6+1"], ["overlap"]),
    (["fly", *BAD_SET], ["w_p"]),
    (["eval"], ["subcommand"]),
    (["eval", "run", "--scenario", "nonexistent"], ["nonexistent"]),
    (["eval", "run", "--scenario", "/etc/passwd"], ["passwd"]),
    (["eval", "run", "--scenario", "station", *BAD_CONFIG], ["/nonexistent/overlay.yaml"]),
    (["eval", "run", "--scenario", "station", *UNKNOWN_KEY], ["no_such_key"]),
    (["eval", "table1", *BAD_SET], ["w_p"]),
    (["eval", "table2", "--scheduler", "tcp://127.0.0.1:1"], ["scheduler"]),
    (["eval", "sweep", "--scenario", "station", "--vary", "ot_mpc.w_p"], ["--vary"]),
    (["eval", "sweep", "--scenario", "station", "--vary", "ot_mpc.w_p=1,-1"], ["w_p"]),
    (["eval", "calibrate", "--scenario", "nonexistent"], ["nonexistent"]),
    (["plot", "/etc/passwd"], ["passwd"]),
    (["plot", "/nonexistent.jsonl"], ["nonexistent"]),
]
ARGPARSE_CASES = [  # argparse's own usage errors: exit 2, its usage text, no traceback
    ["no-such-command"],
    ["run", "--start-mode", "sometimes"],
    ["eval", "run", "--scenario", "station", "--high", "fastest"],
    ["eval", "run", "--scenario", "station", "--duration", "nan"],
    ["eval", "table1", "--seeds", "0"],
    ["eval", "table2", "--state-source", "gps"],
    ["fly", "--duration", "abc"],
    ["bench", "--seed", "x"],
]


@pytest.mark.parametrize("argv,words", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_input_is_one_line_exit_2(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1 and len(err) < 400, err
    assert err.startswith("error:"), err
    for w in words:
        assert w in err, err


@pytest.mark.parametrize("argv", ARGPARSE_CASES, ids=[" ".join(a) for a in ARGPARSE_CASES])
def test_bad_arguments_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage:" in err and "Traceback" not in err


def test_every_command_is_in_the_table():
    covered = {c[0][0] for c in CASES}
    assert set(COMMANDS) <= covered, set(COMMANDS) - covered
