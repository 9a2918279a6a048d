"""`slot-companion plot`: a flight log (and the SITL's ground truth) to a figure; bad logs give exit 2."""

from __future__ import annotations

import json

import numpy as np

from slot_companion.cli import main
from slot_companion.evaluation.plots import load_flight


def _write_logs(tmp_path):
    log, gt = tmp_path / "flight.jsonl", tmp_path / "sitl.jsonl"
    with open(log, "w") as f:
        f.write(json.dumps({"header": {"config": {}}}) + "\n")
        f.write(json.dumps({"kind": "event", "t_s": 0.5, "event": "phase_offboard"}) + "\n")
        for i in range(100):
            t = 1.0 + 0.01 * i
            st = {"mode": "track", "nav": {"p_w_m": [t, 0.0, 1.5]},
                  "object": {"p_w_m": [t + 1.6, 0.0, 0.1], "tr_p_m2": 0.01 + 0.001 * i}}  # fmt: skip
            f.write(json.dumps({"kind": "cycle", "i": i, "t_s": t, "cycle_ms": 4.0, "status": st}) + "\n")
        f.write("not json\n")  # a torn last line is skipped
    with open(gt, "w") as f:
        f.write(json.dumps({"header": {}}) + "\n")
        for i in range(300):
            t = 10.0 + 0.01 * i  # the SITL's clock: OFFBOARD from 11.0 s = the first tracking cycle
            f.write(json.dumps({"t_s": t, "mode": "OFFBOARD" if t >= 11.0 - 1e-9 else "AUTO.LOITER",
                                "pos_w_m": [t - 10.0, 0.0, 1.5], "object_pos_w_m": [t - 10.0 + 1.6, 0.0, 0.1]})
                    + "\n")  # fmt: skip
    return log, gt


def test_plot_draws_a_flight_with_its_ground_truth(tmp_path, capsys):
    log, gt = _write_logs(tmp_path)
    tr = load_flight(log, gt)
    assert len(tr.t) == 100 and tr.events == [(0.5, "phase_offboard")]
    # ground truth aligned on the first OFFBOARD sample: vehicle x = t, object 1.6 m ahead, 1.4 m below
    assert np.allclose(tr.vehicle[:, 0], tr.t, atol=1e-6)
    assert np.allclose(tr.dist, np.hypot(1.6, 1.4), atol=1e-6)
    assert main(["plot", str(log), "--ground-truth", str(gt), "--out", str(tmp_path / "out")]) == 0
    png = tmp_path / "out" / "flight.png"
    assert png.stat().st_size > 10_000 and capsys.readouterr().out.strip() == str(png)


def test_plot_of_a_file_that_is_not_a_flight_log_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.jsonl"
    bad.write_text("root:x:0:0\n" * 50)
    assert main(["plot", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and len(err.splitlines()) == 1
    assert main(["plot", str(tmp_path / "missing.jsonl")]) == 2
