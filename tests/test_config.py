"""Configuration loading: defaults, overlays, overrides, and one-line errors for bad input."""

import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from slot_companion.cli import main
from slot_companion.config import DEFAULT_CONFIG_PATH, ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]


def test_defaults_load_and_are_frozen():
    cfg = load_config()
    assert cfg.ot_mpc.horizon_steps == 10 and cfg.ot_mpc.dt_s == 0.1
    assert cfg.runtime.control_rate_hz == 100.0
    assert cfg.gimbal.n_g == 1 and cfg.gimbal.axes == ("tilt",)
    assert abs(cfg.vehicle.max_thrust_n * cfg.vehicle.hover_thrust - cfg.vehicle.mass_kg * 9.81) < 1e-9
    with pytest.raises(ValidationError):
        cfg.ot_mpc.w_p = 3.0  # frozen


def test_repo_default_is_the_packaged_default():
    assert (REPO / "config" / "default.yaml").resolve() == DEFAULT_CONFIG_PATH.resolve()


def test_overlays_and_overrides_apply_in_order(tmp_path):
    a = tmp_path / "a.yaml"
    a.write_text("ot_mpc:\n  w_p: 5\n  d_min_m: 1.0\n")
    b = tmp_path / "b.yaml"
    b.write_text("ot_mpc:\n  w_p: 7.5\n")
    cfg = load_config([a, b], ["ot_mpc.w_u=[1, 2, 3]", "view_planner.trace_min=1e3"])
    assert cfg.ot_mpc.w_p == 7.5 and cfg.ot_mpc.d_min_m == 1.0
    assert cfg.ot_mpc.w_u == (1.0, 2.0, 3.0)
    assert cfg.view_planner.trace_min == 1000.0  # 1e3 is a float, not a string
    assert load_config([], ["ot_mpc.w_p=0"]).ot_mpc.w_p == 0.0  # naive chasing


def test_two_axis_gimbal_overlay(tmp_path):
    f = tmp_path / "g2.yaml"
    f.write_text(
        "gimbal:\n  joints:\n"
        "    - {axis: pan, min_rad: -3.0, max_rad: 3.0, rate_max_rad_s: 3.0, accel_max_rad_s2: 20.0}\n"
        "    - {axis: tilt, min_rad: -0.3, max_rad: 1.5, rate_max_rad_s: 2.0, accel_max_rad_s2: 10.0}\n"
    )
    assert load_config([f]).gimbal.axes == ("pan", "tilt")


MALFORMED = {
    "unknown_key": ("ot_mpc:\n  w_q: 1.0\n", "ot_mpc.w_q: unknown key"),
    "unknown_group": ("otmpc:\n  w_p: 1.0\n", "otmpc: unknown key"),
    "wrong_type": ("ot_mpc:\n  w_p: high\n", "ot_mpc.w_p"),
    "bool_for_number": ("vehicle:\n  mass_kg: true\n", "vehicle.mass_kg"),
    "dt_zero": ("ot_mpc:\n  dt_s: 0\n", "ot_mpc.dt_s"),
    "dt_negative": ("sl_mpc:\n  dt_s: -0.1\n", "sl_mpc.dt_s"),
    "dmin_ge_dmax": ("ot_mpc:\n  d_min_m: 2.5\n  d_max_m: 2.0\n", "d_min_m must be < d_max_m"),
    "fov_too_wide": ("camera:\n  fov_rad: 3.5\n", "camera.fov_rad"),
    "fov_zero": ("camera:\n  fov_rad: 0.0\n", "camera.fov_rad"),
    "negative_weight": ("sl_mpc:\n  w_pt: [1.0, -2.0, 1.0]\n", "sl_mpc.w_pt.1"),
    "mass_zero": ("vehicle:\n  mass_kg: 0\n", "vehicle.mass_kg"),
    "mass_negative": ("vehicle:\n  mass_kg: -1.3\n", "vehicle.mass_kg"),
    "yaml_syntax": ("ot_mpc:\n  w_p: [1.0,\n  dt_s: 0.1\n", "line"),
    "empty_file": ("", "empty"),
    "list_for_mapping": ("ot_mpc:\n  - 1\n  - 2\n", "ot_mpc"),
    "top_level_list": ("- ot_mpc\n", "top level must be a mapping"),
    "wrong_vector_length": ("ot_mpc:\n  v_max_m_s: [1.0, 1.0]\n", "ot_mpc.v_max_m_s"),
    "nan_value": ("ot_mpc:\n  w_p: .nan\n", "ot_mpc.w_p"),
    "bad_literal": ("runtime:\n  low_level: lqr\n", "runtime.low_level"),
    "gimbal_limits_swapped": (
        "gimbal:\n  joints:\n    - {axis: tilt, min_rad: 1.0, max_rad: 0.0, rate_max_rad_s: 1, accel_max_rad_s2: 1}\n",
        "gimbal.joints.0",
    ),
    "duplicate_key": ("ot_mpc:\n  w_p: 1.0\n  w_p: 2.0\n", "duplicate key"),
    "vio_zero_cov_scale": ("vio:\n  vision_cov_scale: 0.0\n", "vio.vision_cov_scale"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_check_config_rejects_malformed(name, tmp_path, capsys):
    text, expected = MALFORMED[name]
    path = tmp_path / f"{name}.yaml"
    path.write_text(text)
    assert main(["check-config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert expected in err and str(path) in err
    assert "Traceback" not in err


def test_check_config_accepts_default(capsys):
    assert main(["check-config", str(REPO / "config" / "default.yaml")]) == 0


def test_missing_file_and_bad_override():
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(["/nonexistent/x.yaml"])
    with pytest.raises(ConfigError, match="KEY.PATH=VALUE"):
        load_config([], ["ot_mpc.w_p"])
    with pytest.raises(ConfigError, match="ot_mpc.w_p"):
        load_config([], ["ot_mpc.w_p=-1"])


def test_cli_subprocess_never_tracebacks(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"\xff\xfe\x00binary")
    proc = subprocess.run(
        [sys.executable, "-m", "slot_companion", "check-config", str(bad)],
        capture_output=True, text=True, cwd=REPO, timeout=60,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and str(bad) in proc.stderr
    version = subprocess.run(
        [sys.executable, "-m", "slot_companion", "--version"], capture_output=True, text=True, timeout=60
    )
    assert version.returncode == 0 and "slot-companion" in version.stdout
