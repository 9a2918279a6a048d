"""``slot-companion bench --only daemon``: issue 10's figures read off a ``fly`` summary; ``fly`` and the entry fly
the SITL's calibrated sensor model."""

from __future__ import annotations

import numpy as np

from slot_companion.config import SITL_SENSOR_PATH, load_config, sitl_config_files
from slot_companion.evaluation import bench, realtime_bench


def test_the_daemon_entry_flies_the_sitl_and_reports_the_real_time_figures(monkeypatch):
    summary = {
        "result": "completed", "flight_log": "logs/flight-x.jsonl",
        "daemon": {"setpoint_rate_hz": 100.0, "setpoints_sent": 2000, "setpoints_resent": 30, "cycles": 1600,
                   "on_time_share": 0.81, "max_setpoint_gap_s": 0.0234, "overloaded_ticks": 12,
                   "cycle_ms": {"median_ms": 6.0, "p99_ms": 15.0, "max_ms": 30.0, "n": 1600},
                   "setpoint_interval_ms": {"median_ms": 10.0, "p99_ms": 15.5, "max_ms": 23.4, "n": 1999},
                   "loop_lag_ms": {"median_ms": 0.7, "p99_ms": 4.5, "max_ms": 9.0, "n": 2000}},
    }  # fmt: skip
    calls = []

    def fake_fly(config, **kw):
        calls.append({**kw, "sensor_model": config.sensor_model})
        return None, summary

    monkeypatch.setattr("slot_companion.evaluation.sitl_mission.fly", fake_fly)
    out = bench.run(load_config([]), ["daemon"], sitl_config=load_config(sitl_config_files()))["daemon"]
    assert calls and calls[0]["scenario"] == "ellipse" and calls[0]["duration_s"] == realtime_bench.DAEMON_OFFBOARD_S
    assert calls[0]["sensor_model"] == load_config([SITL_SENSOR_PATH]).sensor_model  # as `fly` flies it
    assert out["median_ms"] == 6.0 and out["p99_ms"] == 15.0 and out["n"] == 1600
    assert out["control_rate_hz"] == 80.0  # 1600 cycles in the 20 s that 2000 setpoints at 100 Hz took
    assert out["resent_pct"] == 1.5 and out["on_time_share"] == 0.81
    assert out["setpoint_interval_p99_ms"] == 15.5 and out["max_setpoint_gap_ms"] == 23.4
    assert out["loop_lag_p99_ms"] == 4.5 and out["mission"] == "completed"
    assert np.isfinite(out["control_rate_hz"])


def test_the_fly_command_flies_the_sitls_calibrated_sensor_model_beneath_the_users_config(monkeypatch, tmp_path):
    from slot_companion import cli

    seen = []
    monkeypatch.setattr("slot_companion.evaluation.sitl_mission.fly_command", lambda cfg, args: seen.append(cfg) or 0)
    overlay = tmp_path / "mine.yaml"
    overlay.write_text("ot_mpc:\n  w_p: 3.0\n")
    assert cli.main(["fly", "--config", str(overlay)]) == 0
    sitl = load_config([SITL_SENSOR_PATH]).sensor_model
    assert seen[0].sensor_model == sitl and seen[0].sensor_model != load_config([]).sensor_model
    assert seen[0].ot_mpc.w_p == 3.0
    overlay.write_text("sensor_model:\n  e_rho: 0.01\n")  # the user's file is above it
    assert cli.main(["fly", "--config", str(overlay)]) == 0 and seen[1].sensor_model.e_rho == 0.01


def test_the_bench_command_flies_its_daemon_entry_on_the_sitl_layering_and_the_others_on_the_users(monkeypatch):
    """``bench --only daemon``: the SITL's sensor model beneath ``--config`` and ``--set`` (as ``fly``); before, it was
    copied over them, so ``--set sensor_model...`` did not reach the flight. The other entries: the user's config."""
    from slot_companion import cli

    seen = {}
    monkeypatch.setattr(bench, "ENTRIES", {"daemon": "x:daemon", "cycle": "x:cycle"})
    monkeypatch.setattr(bench.importlib, "import_module", lambda name: type("M", (), {
        "daemon": staticmethod(lambda cfg, rng: seen.setdefault("daemon", cfg) and {}),
        "cycle": staticmethod(lambda cfg, rng: seen.setdefault("cycle", cfg) and {})}))  # fmt: skip
    assert cli.main(["bench", "--only", "daemon", "--only", "cycle", "--set", "sensor_model.e_beta=0.001"]) == 0
    sitl = load_config([SITL_SENSOR_PATH]).sensor_model
    assert seen["daemon"].sensor_model.e_rho == sitl.e_rho and seen["daemon"].sensor_model.e_beta == 0.001
    assert seen["cycle"].sensor_model.e_rho == load_config([]).sensor_model.e_rho != sitl.e_rho
    assert seen["cycle"].sensor_model.e_beta == 0.001
