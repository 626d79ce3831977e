"""Configuration: a bad configuration is a clear error naming the item and what is
accepted, exit status 2, no Python traceback, and no node is started.

Covered: unknown model and cycle names, an invalid cycle CSV (row and rule), an ``--out``
that cannot be written, malformed YAML (file and line), unknown, reserved, mistyped and
out-of-range node parameters (``run_cycle.sh --params``; ``composed plan`` builds every
node's parameter dataclass before any node starts), and a malformed or out-of-range vehicle
parameter file (through the plant's ``params_path`` and through ``ibev-linearize`` /
``ibev-design --params``).
"""

import json
import os
from pathlib import Path

import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_cycle.sh"
VEHICLE = ROOT / "config" / "molina_itb3_liion.yaml"


def run_cycle(args, timeout_s=600.0):
    """run_cycle.sh on the suite's own domain (no node should start)."""
    return procs.run(["bash", SCRIPT, *args], timeout_s, env=dict(os.environ, MPLBACKEND="Agg"))


def params_file(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def assert_rejected_before_any_node(res, out: Path, *fragments):
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    for frag in fragments:
        assert frag in res.stderr, (frag, res.stderr[-2000:])
    if out.is_dir():
        # the nodes log "[INFO] [...] [node]: ..." into run.log; the monitor makes bag/
        for name in ("bag", "report.json", "params.yaml", "plots"):
            assert not (out / name).exists(), name
        log = (out / "run.log").read_text() if (out / "run.log").exists() else ""
        assert "[INFO]" not in log and "[ERROR]" not in log, log[-2000:]
        assert "finished" not in log


def vehicle_with(tmp_path: Path, old: str, new: str) -> Path:
    text = VEHICLE.read_text()
    assert old in text
    return params_file(tmp_path / "vehicle.yaml", text.replace(old, new, 1))


# ------------------------------------------------------------------ run_cycle.sh options


def test_unknown_model_and_out_that_cannot_be_written(tmp_path):
    out = tmp_path / "run"
    res = run_cycle(["--model", "XYZ", "--out", str(out)])
    assert_rejected_before_any_node(res, out, "--model 'XYZ'", "IMK-1 IMK-2", "SMT-2")
    assert not out.exists()  # rejected while parsing the options

    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory\n")
    res = run_cycle(["--out", str(a_file)])
    assert_rejected_before_any_node(res, a_file, f"--out '{a_file}'",
                                    "exists and is not a directory", "accepted:")
    assert a_file.read_text() == "not a directory\n"
    below = a_file / "run"   # mkdir fails even for root
    res = run_cycle(["--out", str(below)])
    assert_rejected_before_any_node(res, below, f"--out '{below}'", "cannot be created",
                                    "accepted: a writable directory")


def test_unknown_cycle_lists_the_accepted_names(tmp_path):
    out = tmp_path / "run"
    res = run_cycle(["--cycle", "nosuch", "--out", str(out)])
    assert_rejected_before_any_node(res, out, "unknown cycle 'nosuch'", "accepted names:",
                                    "flat", "wltc3b", "no node was started")


def test_invalid_cycle_csv_names_row_and_rule(tmp_path):
    csv = tmp_path / "mine.csv"
    csv.write_text("time_s,speed_kmh\n0,0\n1,10\n2,-5\n")
    out = tmp_path / "run"
    res = run_cycle(["--cycle", str(csv), "--out", str(out)])
    assert_rejected_before_any_node(res, out, "row 3 (line 4)", "speed_kmh = -5",
                                    "must be >= 0")


#: --params documents that are rejected, and what the error must say.
PARAMS_CASES = {
    # malformed YAML: the file and the line
    "malformed": ("/**/plant:\n  ros__parameters:\n    u_min: -0.5\n   u_max: 0.5\n",
                  ["malformed YAML at line 4", "--params file"]),
    # out of range: node, parameter, value, accepted range (the dataclass' validation)
    "plant-range": ("/**/plant:\n  ros__parameters:\n    u_min: -3.0\n",
                    ["node plant: u_min: -3.0 is out of range", "accepted [-1.0, 1.0]"]),
    "estimator-choice": ("/**/estimator:\n  ros__parameters:\n    x0_source: guess\n",
                         ["node estimator: x0_source: 'guess' is not accepted",
                          "plant_state, x_op, zeros"]),
    # unknown parameter and unknown node: the accepted names
    "unknown-param": ("/**/controller:\n  ros__parameters:\n    gain: 3.0\n",
                      ["controller.gain: unknown parameter", "accepted:", "q_diag"]),
    "unknown-node": ("/**/truck:\n  ros__parameters:\n    u_min: 0.0\n",
                     ["node key '/**/truck' is not accepted", "/**/plant"]),
    # a value run_cycle.sh derives from its options, and a wrong type
    "reserved": ("/**/plant:\n  ros__parameters:\n    rate_hz: 50.0\n",
                 ["plant.rate_hz: set by run_cycle.sh from its options"]),
    "type": ("/**/plant:\n  ros__parameters:\n    max_steps: ten\n",
             ["plant.max_steps: 'ten' is a str; accepted: an integer"]),
    "not-a-block": ("/**/plant:\n  u_min: 0.0\n", ["accepted: {ros__parameters:"]),
}


@pytest.mark.parametrize("case", ["malformed", "plant-range", "unknown-node"])
def test_params_file_errors_through_run_cycle(tmp_path, case):
    text, fragments = PARAMS_CASES[case]
    out = tmp_path / "run"
    res = run_cycle(["--params", str(params_file(tmp_path / "p.yaml", text)),
                     "--out", str(out)])
    assert_rejected_before_any_node(res, out, *fragments, "no node was started")


def test_vehicle_parameter_file_through_the_plant_params_path(tmp_path):
    bad = vehicle_with(tmp_path, "r_m_ohm: {value: 0.01241", "r_m_ohm: {value: 99.0")
    p = params_file(tmp_path / "p.yaml",
                    f"/**/plant:\n  ros__parameters:\n    params_path: {bad}\n")
    out = tmp_path / "run"
    res = run_cycle(["--params", str(p), "--out", str(out)])
    assert_rejected_before_any_node(res, out, "plant.params_path", str(bad),
                                    "motor.r_m_ohm = 99.0", "[1e-05, 10.0] ohm")


# ------------------------------------------------------------------ composed plan, in process


@pytest.fixture
def linear_model(imk1_linear_model):
    return imk1_linear_model


def plan(tmp_path, linear_model, overrides=None, **kw):
    from ibev_energy.monitor.composed import plan as composed_plan
    args = dict(model="IMK-1", cycle="flat", estimator="kalman", rate_hz=100.0, noise=False,
                seed=0)
    args.update(kw)
    return composed_plan(linear_model=linear_model, out=tmp_path / "run",
                         defaults=ROOT / "config" / "run_defaults.yaml",
                         overrides=overrides, **args)


@pytest.mark.parametrize("node,param,value,fragment", [
    ("profile", "ready_timeout_s", 0.0, "ready_timeout_s: 0.0 is out of range"),
    ("plant", "u_max", -2.0, "u_max: -2.0 is out of range"),
    ("plant", "u_min", 1.0, "u_min, u_max: [1.0, 1.0], accepted u_min < u_max"),
    ("estimator", "output_field", "torque", "'torque' is not accepted"),
    ("controller", "q_diag", "1,x", "q_diag: '1,x' is not a comma-separated list"),
    ("energy_monitor", "publish_period_s", 0.0, "publish_period_s: 0.0 is out of range"),
    ("energy_monitor", "bag_name", "../x", "bag_name: '../x' is not accepted"),
])
def test_plan_validates_every_node_before_start(tmp_path, linear_model, node, param, value,
                                                fragment):
    import yaml
    from ibev_msgs_py.errors import ConfigError
    p = params_file(tmp_path / "p.yaml", yaml.safe_dump(
        {f"/**/{node}": {"ros__parameters": {param: value}}}))
    with pytest.raises(ConfigError, match=f"node {node}: ") as info:
        plan(tmp_path, linear_model, overrides=p)
    assert fragment in str(info.value)


def test_plan_merges_overrides_over_defaults_and_resolves_the_vehicle(tmp_path, linear_model,
                                                                     monkeypatch):
    monkeypatch.chdir(ROOT)
    p = params_file(tmp_path / "p.yaml", "/**/controller:\n  ros__parameters:\n"
                    "    ready_timeout_s: 30\n/**/plant:\n  ros__parameters:\n"
                    "    params_path: config/molina_itb3_liion.yaml\n")
    run = plan(tmp_path, linear_model, overrides=p)
    assert run.n_steps == 1500
    ctl = run.params["controller"]
    assert ctl["ready_timeout_s"] == 30.0 and isinstance(ctl["ready_timeout_s"], float)
    assert ctl["u_min"] == -1.0  # from config/run_defaults.yaml
    plant = run.params["plant"]
    assert Path(plant["params_path"]).is_absolute()
    assert Path(plant["params_path"]).resolve() == VEHICLE.resolve()


@pytest.mark.parametrize("case", sorted(PARAMS_CASES))
def test_params_file_errors_in_plan(tmp_path, linear_model, case):
    from ibev_msgs_py.errors import ConfigError
    text, fragments = PARAMS_CASES[case]
    with pytest.raises(ConfigError) as info:
        plan(tmp_path, linear_model, overrides=params_file(tmp_path / "p.yaml", text))
    for frag in fragments:
        assert frag in str(info.value)


def test_plan_malformed_vehicle_file_names_file_and_line(tmp_path, linear_model):
    from ibev_msgs_py.errors import ConfigError
    bad = vehicle_with(tmp_path, "gear:\n", "gear:\n  n_g: {value: [1.3,\n")
    p = params_file(tmp_path / "p.yaml",
                    f"/**/plant:\n  ros__parameters:\n    params_path: {bad}\n")
    with pytest.raises(ConfigError, match=r"plant.params_path .*vehicle.yaml: malformed YAML "
                                          r"at line \d+"):
        plan(tmp_path, linear_model, overrides=p)


# ------------------------------------------------------------------ the CLIs' vehicle files


@pytest.mark.parametrize("cli", ["ibev-linearize", "ibev-design"])
def test_cli_vehicle_file_errors(tmp_path, cli, capsys):
    if cli == "ibev-linearize":
        from ibev_plant.cli import main
    else:
        from ibev_controller.cli import main
    oor = vehicle_with(tmp_path, "k_c: {value: 1.0", "k_c: {value: 50.0")
    assert main(["--model", "IMK-1", "--params", str(oor)]) == 2
    err = capsys.readouterr().err
    assert "motor.k_c = 50.0 is outside the accepted range [0.01, 10.0]" in err
    malformed = params_file(tmp_path / "m.yaml", "motor:\n  k_t_nm_per_a: {value: [0.078\n")
    assert main(["--model", "IMK-1", "--params", str(malformed)]) == 2
    err = capsys.readouterr().err
    assert f"--params {malformed}: malformed YAML at line" in err
    assert main(["--model", "IMK-1", "--params", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml" in capsys.readouterr().err
