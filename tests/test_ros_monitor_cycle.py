"""run_cycle.sh end to end with the drive-cycle pair (``--estimator kalman_im --controller
lqi_ff``), the bag side: rosbag2 v9 + mcap, per-topic counts == steps with rosbags and with
the independent mcap reader, ``ibev-analyse`` on the bag alone reproduces ``report.json``,
the Fig. 7 plots exist, and the run equals the offline reference engine step by step (every
command and estimate of the bag against the engine's trace) and in its energies.

The cycle is a 13 s stop-and-go trace: standstill with zero reference, a ramp the drive
cannot follow (current-limited: the applied duty is not the command), a stop with the
regeneration limit and the friction brake, standstill again (the law's hold). Runs the real
scripts/run_cycle.sh (~20 s per mode), so it is slow. The paper's pair is compared with the
offline runner in ``tests/test_ros_run_cycle.py``.
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader

from ibev_msgs_py import contract, procs

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

pytestmark = [pytest.mark.ros, pytest.mark.slow]

#: Fields that must equal the offline reference engine to 1e-9 relative (the plant's books
#: and the per-step statistics, same arithmetic in both runtimes; in practice bit for bit).
EXACT = ("duration_s", "distance_km", "J1", "J2", "J3", "J4", "E1_V2s", "E2_Wh", "E3_Wh",
         "E4_Wh", "E4_traction_Wh", "E4_regen_Wh", "friction_brake_Wh", "Wh_per_km",
         "soc_start", "speed_rmse_kmh", "speed_max_err_kmh", "saturated_s", "steps")


PAIR = ("--estimator", "kalman_im", "--controller", "lqi_ff")
STOP_GO = ("# stop and go: stand 1 s, 0-20 km/h in 2 s (current-limited), hold, stop, stand\n"
           "time_s,speed_kmh\n0,0\n1,0\n3,20\n7,20\n11,0\n13,0\n")
STEPS = 1300


def assert_blocks_match(rep, off, rel=1e-6):
    """``drive_quality`` and ``estimation_error`` of a ROS report equal the offline ones."""
    dq, dq_off = rep["drive_quality"], off["drive_quality"]
    assert set(dq) == set(dq_off)
    assert dq["band_outside_s"] > 0 and dq["steps_filled"] == 0  # the flat start leaves it
    for key, want in dq_off.items():
        got = dq[key]
        if key == "band_excursion_list":
            assert [e["kind"] for e in got] == [e["kind"] for e in want]
            for a, b in zip(got, want):
                for f in ("start_s", "end_s", "worst_deviation_kmh", "steps"):
                    assert a[f] == pytest.approx(b[f], rel=rel, abs=1e-12), (key, f)
        elif isinstance(want, float):
            assert got == pytest.approx(want, rel=rel, abs=1e-12), key
        else:
            assert got == want, key
    ee, ee_off = rep["estimation_error"], off["estimation_error"]
    assert set(ee) == set(ee_off) and ee_off  # the design labels with a true plant state
    for label, want in ee_off.items():
        assert ee[label]["unit"] == want["unit"]
        for f in ("rms", "max"):
            assert ee[label][f] == pytest.approx(want[f], rel=rel, abs=1e-12), (label, f)


@pytest.fixture(scope="module")
def offline(tmp_path_factory):
    """The cycle file, the offline reference engine's report and its per-step trace."""
    from ibev_energy.offline.runner import Scenario, run_scenario
    base = tmp_path_factory.mktemp("stopgo")
    cycle = base / "stopgo.csv"
    cycle.write_text(STOP_GO)
    trace = base / "trace.csv"
    rep = run_scenario(Scenario(model="IMK-1", cycle=str(cycle), estimator="kalman_im",
                                controller="lqi_ff"), engine="reference",
                       trace_path=trace).report
    with open(trace) as f:
        rows = list(csv.DictReader(f))
    cols = list(rows[0])
    table = np.array([[float(r[c]) for c in cols] for r in rows])
    # the trace must hold what the test is about: the drive's limit and the friction brake
    # (applied duty != command), and a standstill with zero reference after the stop
    u, u_a = table[:, cols.index("u_c")], table[:, cols.index("u_applied")]
    assert np.nanmax(np.abs(u - u_a)) > 0.5 and rep["friction_brake_Wh"] > 0.1
    assert rep["current_limited_s"] > 1.0 and rep["regen_limited_s"] > 1.0
    return cycle, rep, cols, table


def bag_loop_values(bag: Path):
    """``{step: u_c}`` of ``control/command`` and ``{step: x_hat}`` of ``estimator/state``."""
    from ibev_energy.monitor import bag as bagio
    dt_ns = contract.dt_ns_from_rate(100.0)
    cmds, ests = {}, {}
    with Reader(bag) as r:
        cons = [c for c in r.connections
                if c.topic in ("/" + contract.COMMAND, "/" + contract.ESTIMATE)]
        for con, _, raw in r.messages(connections=cons):
            msg = bagio.deserialize(raw, con.msgtype)
            k, rem = divmod(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, dt_ns)
            assert rem == 0
            if con.topic.endswith(contract.COMMAND):
                cmds[k] = msg.vector.x
            else:
                ests[k] = np.array(msg.position)
    return cmds, ests


@pytest.mark.parametrize("mode", ["processes", "composed"])
def test_run_cycle_bag_counts_and_analyse_reproduces_report(tmp_path, mode, offline,
                                                            run_script, ros_env):
    cycle, offline_rep, cols, table = offline
    out = tmp_path / "run"
    env = ros_env()
    plots = mode == "composed"  # the Fig. 7 pass over the bag once is enough
    proc = run_script(["--cycle", cycle, *PAIR, "--mode", mode, "--out", out]
                      + ([] if plots else ["--no-plots"]), env=env)
    assert proc.returncode == 0, proc.describe()
    rep = json.loads((out / "report.json").read_text())
    assert rep["complete"] is True and rep["energy_source"] == "plant"
    assert (rep["estimator"], rep["controller"]) == ("kalman_im", "lqi_ff")
    steps = rep["steps"]
    assert steps == STEPS and rep["missing_steps"] == 0 and rep["rejected_total"] == 0

    bag = out / "bag"
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    with Reader(bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
    with open(next(bag.glob("*.mcap")), "rb") as f:
        mcounts = {}
        for _, ch, _ in make_reader(f).iter_messages():
            mcounts[ch.topic] = mcounts.get(ch.topic, 0) + 1
    for t in contract.loop_topics():
        if t.name == contract.GRADE_REFERENCE:
            continue  # the flat profile has no grade
        name = "/" + t.name
        assert counts[name] == steps, name
        assert mcounts[name] == steps, name
    assert counts["/" + contract.PROFILE_END] == 1

    res = procs.run([BIN / "ibev-analyse", bag, "--json"], 600.0, env=env)
    assert res.returncode == 0, res.describe()
    again = json.loads(res.stdout)
    again.pop("bag_reader")
    again.pop("bag_truncated")
    # the other nodes' input counters come on run/input_counts: the bag carries them too
    assert rep["input_rejections_total"] == 0 and rep["input_dropped_total"] == 0
    assert sorted(rep["input_rejections"]) == ["/controller", "/estimator", "/plant",
                                               "/profile"]
    assert rep["input_counts_missing"] == []
    assert again == rep

    # the ROS run equals the offline reference engine: every step's command and estimate
    cmds, ests = bag_loop_values(bag)
    assert sorted(cmds) == sorted(ests) == list(range(STEPS))
    u_ros = np.array([cmds[k] for k in range(STEPS)])
    np.testing.assert_allclose(u_ros, table[:, cols.index("u_c")], rtol=0, atol=1e-9)
    xcols = [i for i, c in enumerate(cols) if c.startswith("xhat_")]
    x_ros = np.array([ests[k] for k in range(STEPS)])
    np.testing.assert_allclose(x_ros, table[:, xcols], rtol=1e-9, atol=1e-9)
    for key in EXACT:
        assert rep[key] == pytest.approx(offline_rep[key], rel=1e-9, abs=1e-12), key
    # the drive-quality and estimation-error blocks: the same kernel fed the same numbers
    assert_blocks_match(rep, offline_rep)
    # soc_end: the runner measures once more at t_N after the last step; the bus carries
    # samples up to t_{N-1} only (unless plant/energy books soc_frac), one step of discharge
    assert rep["soc_end"] == pytest.approx(offline_rep["soc_end"], abs=1e-5)

    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert (len(pngs) == 7 and "fig7_all.png" in pngs) if plots else pngs == []
