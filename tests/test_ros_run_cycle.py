"""scripts/run_cycle.sh end to end: both modes, energies equal to the offline runner,
repeatable, namespaced; the option interface."""

import json
from pathlib import Path

import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_cycle.sh"
ENERGY_KEYS = ("E1_V2s", "E2_Wh", "E3_Wh", "E4_Wh", "E4_traction_Wh", "E4_regen_Wh", "J1",
               "J2", "J3")


@pytest.fixture(scope="module")
def offline_flat():
    from ibev_energy.offline.runner import Scenario, run_scenario
    return run_scenario(Scenario(model="IMK-1", cycle="flat", estimator="kalman",
                                 controller="lqi"), engine="reference").report


#: The energy monitor finalises a step one second (100 steps) after it; a command that
#: reaches the plant within half of that reaches the monitor in time.
ON_TIME_MS = 500.0


def latency_of(log_text):
    """The plant's ``IBEV_LATENCY`` record (ibev_plant.latency) printed in a log."""
    lines = [ln for ln in log_text.splitlines() if ln.startswith("IBEV_LATENCY ")]
    assert len(lines) == 1, lines
    return json.loads(lines[0].split(" ", 1)[1])


def assert_realtime_run_accounted(rep, latency, stderr):
    """A realtime run is complete, and lossless when every command was on time (the plant's
    own latency record says so). On a machine too busy for that, a command later than the
    monitor's window is rejected as stale: the loss is not hidden, the report and the
    summary line count it alike. Lossless cannot be demanded of a wall-clock loop whose
    machine stalls it for a second. Nor can the end step be: a stall longer than the loop
    queues (depth 100) loses samples at the profile, and a profile that never got the
    sample of the cycle's last step ends at the first later one (the profile node's rule)."""
    assert rep["complete"] is True and rep["last_step"] == rep["end_step"], \
        (rep["last_step"], rep["end_step"])
    assert rep["duplicate_steps"] == 0
    if latency["max_ms"] < ON_TIME_MS:
        assert rep["last_step"] == 1499, rep["last_step"]
    else:
        assert rep["last_step"] >= 1499, rep["last_step"]
    # the plant takes a command only within its period, and learns the end from a latched
    # message: on a stalled machine the last command can come after the plant's last tick,
    # and the end a few ticks late. Its own record says whether every period was kept.
    assert latency["steps"] >= 1500 and latency["commands"] <= latency["steps"], latency
    if latency["missed"] == 0:
        assert latency["steps"] == 1500 and latency["commands"] == 1500, latency
    n = rep["missing_steps"]
    if latency["max_ms"] < ON_TIME_MS:
        assert n == 0 and "lossless" not in rep, (rep["missing_by_topic"], latency)
        assert "run complete, lossless; 1500 steps" in stderr
    else:
        assert n == sum(rep["missing_by_topic"].values()), rep["missing_by_topic"]
        assert rep.get("lossless", True) is (n == 0)
        assert ("run complete, lossless; 1500 steps" if n == 0
                else f"run complete, NOT lossless ({n} missing)") in stderr
        print(f"\nrealtime run on a busy machine: commands up to {latency['max_ms']:.0f} ms "
              f"late, {n} (topic, step) pair(s) missing, counted in the report")


def assert_energies_match(rep, ref, rel=1e-6):
    for key in ENERGY_KEYS:
        assert rep[key] == pytest.approx(ref[key], rel=rel, abs=1e-12), key


def test_help_and_bad_options_fail_with_the_accepted_list():
    h = procs.run(["bash", SCRIPT, "--help"], 120.0)
    assert h.returncode == 0
    for opt in ("--model", "--cycle", "--estimator", "--mode", "--rate-hz", "--noise",
                "--seed", "--out"):
        assert opt in h.stdout
    bad = procs.run(["bash", SCRIPT, "--mode", "threads"], 120.0)
    assert bad.returncode == 2 and "accepted: processes composed" in bad.stderr
    unknown = procs.run(["bash", SCRIPT, "--colour"], 120.0)
    assert unknown.returncode == 2 and "--estimator" in unknown.stderr
    seed = procs.run(["bash", SCRIPT, "--seed", "-3"], 120.0)
    assert seed.returncode == 2 and "integer >= 0" in seed.stderr
    tm = procs.run(["bash", SCRIPT, "--time-mode", "fast"], 120.0)
    assert tm.returncode == 2 and "accepted: sim realtime" in tm.stderr


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["composed", "processes"])
def test_flat_cycle_matches_ibev_sim(mode, tmp_path, offline_flat, run_script):
    out = tmp_path / mode
    plots = mode == "composed"  # processes: --no-plots, the run and its report alike
    # the paper's pair (the drive-cycle default: test_ros_monitor_cycle.py)
    res = run_script(["--mode", mode, "--estimator", "kalman", "--controller", "lqi",
                      "--out", out] + ([] if plots else ["--no-plots"]), IBEV_PROGRESS_S="0.5")
    assert res.returncode == 0, res.describe()
    rep = json.loads((out / "report.json").read_text())
    # the run talks: progress while it runs, a summary at the end, times without round-off
    assert "1500 steps (15.0 s simulated)" in res.stderr
    assert "progress: " in res.stderr and "s of 15.0 s simulated" in res.stderr
    assert f"energy E4 {rep['E4_Wh']:.4g} Wh" in res.stderr
    assert "run complete, lossless; 1500 steps" in res.stderr
    assert rep["complete"] is True
    assert rep["steps"] == offline_flat["steps"] == 1500
    assert rep["missing_steps"] == 0 and rep["duplicate_steps"] == 0
    assert_energies_match(rep, offline_flat)
    for name in ("bag", "run.log", "params.yaml", "linear_model.json"):
        assert (out / name).exists(), name
    if plots:
        assert sorted(p.name for p in (out / "plots").glob("*.png"))
    else:
        assert not (out / "plots").exists()
        assert "no plots: --no-plots" in res.stderr


@pytest.mark.ros
@pytest.mark.slow
def test_two_composed_runs_are_identical_and_namespace_works(tmp_path, run_script):
    a, b = tmp_path / "a", tmp_path / "b"
    ra = run_script(["--mode", "composed", "--estimator", "none", "--no-plots", "--out", a])
    rb = run_script(["--mode", "composed", "--estimator", "none", "--no-plots", "--out", b, "--",
                     "-r", "__ns:=/car1"])
    assert ra.returncode == 0, ra.describe()
    assert rb.returncode == 0, rb.describe()
    rep_a = json.loads((a / "report.json").read_text())
    rep_b = json.loads((b / "report.json").read_text())
    for key in ENERGY_KEYS:
        assert rep_a[key] == rep_b[key], key  # bit-identical, namespaced or not
    from rosbags.rosbag2 import Reader
    with Reader(b / "bag") as reader:
        topics = {c.topic for c in reader.connections}
    assert "/car1/control/command" in topics and "/car1/plant/energy" in topics
    assert "/control/command" not in topics


@pytest.mark.ros
@pytest.mark.slow
def test_realtime_flat_cycle_runs_on_the_wall_clock_accounted(tmp_path, run_script):
    """The simulated plant on the wall clock: the run lasts about the cycle (15 s; not much
    less, or it was not realtime); lossless when the commands were on time, and any loss
    counted when the machine was too busy for that."""
    import time
    out = tmp_path / "rt"
    t0 = time.monotonic()
    res = run_script(["--time-mode", "realtime", "--mode", "composed", "--no-plots",
                      "--out", out])
    wall_s = time.monotonic() - t0
    assert res.returncode == 0, res.describe()
    assert "time_mode=realtime" in res.stderr
    rep = json.loads((out / "report.json").read_text())
    assert_realtime_run_accounted(rep, latency_of((out / "run.log").read_text()), res.stderr)
    assert wall_s >= 14.0, wall_s  # 1500 periods of 10 ms cannot pass faster
    assert rep["drive_quality"]["dq_steps"] == 1500


def test_external_plant_needs_realtime_and_a_known_value():
    sim = procs.run(["bash", SCRIPT, "--plant", "external"], 120.0)
    assert sim.returncode == 2 and "--plant external needs --time-mode realtime" in sim.stderr
    bad = procs.run(["bash", SCRIPT, "--plant", "hil", "--time-mode", "realtime"], 120.0)
    assert bad.returncode == 2 and "accepted: sim external" in bad.stderr
    wait = procs.run(["bash", SCRIPT, "--plant", "external", "--time-mode", "realtime"], 120.0,
                     env=dict(__import__("os").environ, IBEV_DRIVER_TIMEOUT_S="0"))
    assert wait.returncode == 2 and "IBEV_DRIVER_TIMEOUT_S '0'" in wait.stderr


def _alive(pids):
    import os
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        alive.append(pid)
    return alive


@pytest.mark.ros
@pytest.mark.slow
def test_external_plant_without_a_driver_exits_nonzero_and_leaves_no_process(tmp_path,
                                                                             run_script):
    out = tmp_path / "nodriver"
    res = run_script(["--plant", "external", "--time-mode", "realtime", "--mode", "composed",
                      "--out", out], IBEV_DRIVER_TIMEOUT_S="5")
    assert res.returncode == 1, res.describe()
    assert "publishes plant/start once, latched" in res.stderr  # what a driver must do
    assert "found no vehicle driver within 5 s" in res.stderr
    assert "no publisher of plant/start, plant/joint_states" in (out / "run.log").read_text()
    pids = [int(line.split()[1]) for line in (out / "pids").read_text().splitlines()]
    assert len(pids) == 2 and _alive(pids) == []  # composed and driver_wait, both gone


@pytest.mark.ros
@pytest.mark.slow
def test_external_plant_with_a_driver_process_runs_accounted(tmp_path, ros_env):
    """The simulated plant started by hand as the 'driver' (it keeps the contract and the
    start protocol) on the run's parameters: the same run directory, complete, lossless
    when the commands were on time (see assert_realtime_run_accounted)."""
    import time
    out = tmp_path / "ext"
    env = ros_env()
    run = procs.Child(["bash", str(SCRIPT), "--plant", "external", "--time-mode", "realtime",
                       "--mode", "composed", "--no-plots", "--out", str(out)], env=env,
                      log_dir=tmp_path / "script", name="run_cycle",
                      extra_logs=[out / "run.log"])
    t_end = time.monotonic() + 300.0
    while not (out / "params.yaml").exists():
        assert run.running() and time.monotonic() < t_end, run.describe()
        time.sleep(0.1)
    driver = procs.Child([str(ROOT / ".venv" / "bin" / "plant"), "--ros-args", "--params-file",
                          str(out / "params.yaml")], env=env, log_dir=tmp_path / "driver",
                         name="driver")
    try:
        assert run.wait(600.0) == 0, run.describe()
        assert driver.wait(60.0) == 0, driver.describe()
    finally:
        driver.stop()
        run.stop()
    rep = json.loads((out / "report.json").read_text())
    assert_realtime_run_accounted(rep, latency_of(driver.out_path.read_text()),
                                  run.err_path.read_text())
    assert "driver_wait: driver found" in (out / "run.log").read_text()


@pytest.mark.ros
@pytest.mark.slow
def test_signals_that_are_not_a_stop_do_not_end_a_run(tmp_path, ros_env):
    """run_cycle.sh ends a run on INT or TERM only. Its timeout and fault grace period are
    children it waits for, not signals to itself: bash 5.2 aborts a script (exit 2) when a
    trap runs while it parses a command substitution. USR1 and USR2 sent all through a run
    change nothing: the run completes, exit 0 (when they were its timers' signals, they
    stopped the run as timed out, or killed the script)."""
    import os
    import signal
    import time
    cycle = tmp_path / "short.csv"
    cycle.write_text("# 3 s: a ramp to 10 km/h, held\ntime_s,speed_kmh\n0,0\n1,10\n3,10\n")
    out = tmp_path / "usr"
    run = procs.Child(["bash", str(SCRIPT), "--mode", "composed", "--cycle", str(cycle),
                       "--no-plots", "--out", str(out)], env=ros_env(),
                      log_dir=tmp_path / "script", name="run_cycle",
                      extra_logs=[out / "run.log"])
    sent = 0
    try:
        t_end = time.monotonic() + 600.0
        while not (out / "run.log").exists():  # the script is past its first lines
            assert run.running() and time.monotonic() < t_end, run.describe()
            time.sleep(0.01)
        while run.running():
            assert time.monotonic() < t_end, run.describe()
            try:
                os.kill(run.pid, signal.SIGUSR1 if sent % 2 else signal.SIGUSR2)
                sent += 1
            except ProcessLookupError:
                break
            time.sleep(0.005)  # a signal every 5 ms, all through the run
        assert run.wait(60.0) == 0, run.describe()
    finally:
        run.stop()
    assert sent > 100
    rep = json.loads((out / "report.json").read_text())
    assert rep["complete"] is True and rep["last_step"] == rep["end_step"] == 299


@pytest.mark.ros
@pytest.mark.slow
def test_the_run_timeout_stops_a_run_that_takes_too_long(tmp_path, run_script):
    """IBEV_RUN_TIMEOUT_S: a realtime flat cycle (15 s) given 4 s is stopped as timed out,
    exit 1, every node stopped, the report incomplete."""
    out = tmp_path / "slow"
    res = run_script(["--time-mode", "realtime", "--mode", "composed", "--no-plots",
                      "--out", out], IBEV_RUN_TIMEOUT_S="4")
    assert res.returncode == 1, res.describe()
    assert "error: timeout after 4 s (IBEV_RUN_TIMEOUT_S); stopping the nodes" in res.stderr
    rep = json.loads((out / "report.json").read_text())
    assert rep["complete"] is False and rep["last_step"] < 1499
    pids = [int(line.split()[1]) for line in (out / "pids").read_text().splitlines()]
    assert _alive(pids) == []
