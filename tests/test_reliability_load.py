"""Load: four namespaced vehicles (/car1 .. /car4) in one ROS domain at once.

Four ``scripts/run_cycle.sh`` in processes mode (20 node processes), the same
``ROS_DOMAIN_ID``, ``-- -r __ns:=/carN``, four *different* scenarios so that cross-talk
would show in the energies and the message counts. Each run must

* equal its solo result: the offline runner (what ``ibev-sim --json`` prints) to 1e-6
  relative on E1..E4, J1..J3 and the step count, and, for one of the four, a solo
  ``run_cycle.sh`` run (no namespace) exactly (lock-step is bit-repeatable);
* have a bag that holds only its own namespace's topics, exactly one message per step on
  every per-step topic (one per stamp 0 .. N-1), and 0 missing, duplicate and rejected.

The wall times (four together, one solo) are printed (``pytest -s``).
"""

import json
import time
from pathlib import Path

import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_cycle.sh"
#: Four vehicles, 20 processes on two cores: 40 s here idle, sized for a machine 5x slower.
TIMEOUT_S = 900.0
KEYS = ("E1_V2s", "E2_Wh", "E3_Wh", "E4_Wh", "J1", "J2", "J3")
#: namespace -> (run_cycle.sh options, the same scenario for the offline runner)
CARS = {
    "car1": (["--model", "IMK-1"], dict(model="IMK-1")),
    "car2": (["--model", "IMK-3"], dict(model="IMK-3")),
    "car3": (["--model", "IMK-1", "--noise", "--seed", "3"],
             dict(model="IMK-1", noise=True, seed=3)),
    "car4": (["--model", "SMK-1"], dict(model="SMK-1")),
}
SOLO = "car2"


def start(args, out: Path, env, ns=None):
    """run_cycle.sh in the background, in a process group of its own (all vehicles share
    one domain on purpose: cross-talk would show)."""
    cmd = ["bash", SCRIPT, *args, "--mode", "processes", "--no-plots", "--out", out]
    if ns:
        cmd += ["--", "-r", f"__ns:=/{ns}"]
    return procs.Child(cmd, env=env, log_dir=out.parent / "logs", name=out.name,
                       extra_logs=[out / "run.log"])


def bag_steps(bag: Path):
    """{topic: [step index of each message]} of a run's bag (stamps / dt = 10 ms)."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(bag) as reader:
        for conn in reader.connections:
            out.setdefault(conn.topic, [])
        for conn, _, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            stamp = getattr(msg, "clock", None) or getattr(getattr(msg, "header", None),
                                                           "stamp", None)
            out[conn.topic].append(None if stamp is None else
                                   (stamp.sec * 10**9 + stamp.nanosec) / 1e7)
    return out


@pytest.mark.slow
@pytest.mark.ros
def test_four_namespaced_vehicles_in_one_domain(tmp_path, ros_env):
    from ibev_energy.offline.runner import Scenario, run_scenario
    from ibev_msgs_py import contract

    env = ros_env()
    t0 = time.monotonic()
    runs = {ns: start(args, tmp_path / ns, env, ns) for ns, (args, _) in CARS.items()}
    t_end = time.monotonic() + TIMEOUT_S  # one deadline: the four run at once
    try:
        for ns, child in runs.items():
            child.wait(max(1.0, t_end - time.monotonic()))
    finally:
        for child in runs.values():
            child.stop()
    wall_four_s = time.monotonic() - t0
    for ns, child in runs.items():
        assert child.returncode == 0, (ns, child.describe())

    t0 = time.monotonic()
    solo = start(CARS[SOLO][0], tmp_path / "solo", env)
    assert solo.wait(TIMEOUT_S) == 0, solo.describe()
    wall_solo_s = time.monotonic() - t0

    # every loop topic carries one message per step (flat has no grade reference)
    per_step = [t.name for t in contract.loop_topics() if t.name != contract.GRADE_REFERENCE]
    lines = [f"four vehicles together: {wall_four_s:.1f} s wall; one solo ({SOLO}): "
             f"{wall_solo_s:.1f} s"]
    for ns, (_, scenario) in CARS.items():
        rep = json.loads((tmp_path / ns / "report.json").read_text())
        ref = run_scenario(Scenario(cycle="flat", **scenario)).report  # the defaults of both
        assert rep["complete"] is True, ns
        assert rep["steps"] == ref["steps"] == 1500, ns
        assert (rep["missing_steps"], rep["duplicate_steps"], rep["rejected_total"]) \
            == (0, 0, 0), (ns, rep["missing_by_topic"], rep["duplicates_by_topic"])
        for key in KEYS:
            assert rep[key] == pytest.approx(ref[key], rel=1e-6, abs=1e-12), (ns, key)
        worst = max(abs(rep[k] - ref[k]) / max(abs(ref[k]), 1e-300) for k in KEYS)
        lines.append(f"{ns} {' '.join(CARS[ns][0])}: E4 {rep['E4_Wh']:.12f} Wh, ibev-sim "
                     f"{ref['E4_Wh']:.12f} Wh; max rel diff over E1..E4, J1..J3 {worst:.1e}")

        steps = bag_steps(tmp_path / ns / "bag")
        foreign = [t for t in steps if not t.startswith(f"/{ns}/")]
        assert not foreign, (ns, foreign)  # no other vehicle's topic in this bag
        for name in per_step:
            got = steps.get(f"/{ns}/{name}")
            assert got is not None, (ns, name)
            first = 1 if name == contract.PLANT_ENERGY else 0  # energy: stamped t_{k+1}
            assert sorted(got) == list(range(first, first + 1500)), (ns, name, len(got))
        assert steps.get(f"/{ns}/{contract.GRADE_REFERENCE}", []) == []
        assert len(steps[f"/{ns}/{contract.PROFILE_END}"]) == 1

    solo = json.loads((tmp_path / "solo" / "report.json").read_text())
    namespaced = json.loads((tmp_path / SOLO / "report.json").read_text())
    for key in KEYS + ("steps", "E4_traction_Wh", "E4_regen_Wh", "soc_end", "distance_km"):
        assert solo[key] == namespaced[key], key  # bit-identical, alone or with three others
    print("\n" + "\n".join(lines))
