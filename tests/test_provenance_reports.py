"""Every report says what produced it: the offline report and the ROS run's plan carry the
code version, the package versions and a hash of the resolved parameters."""

import pytest

from ibev_msgs_py import provenance

CYCLE = "time_s,speed_kmh\n0,0\n1,10\n2,10\n"


def _offline(**kw):
    from ibev_energy.offline.runner import Scenario, run_scenario
    return run_scenario(Scenario(model="IMK-1", cycle="flat", **kw), engine="reference").report


def test_offline_report_hash_follows_the_scenario():
    a, b, c = _offline(seed=0), _offline(seed=0), _offline(seed=1)
    assert a["params_sha256"] == b["params_sha256"] != c["params_sha256"]
    assert a["code_commit"] == (provenance.code_version()["commit"] or "")
    assert "numpy=" in a["package_versions"]


@pytest.fixture(scope="module")
def planned(tmp_path_factory, imk1_linear_model):
    from ibev_energy.monitor import composed

    base = tmp_path_factory.mktemp("plan")
    (base / "c.csv").write_text(CYCLE)

    def monitor_block(name, seed=0):
        out = base / name
        return composed.plan("IMK-1", str(base / "c.csv"), "kalman", 100.0, False, seed,
                             imk1_linear_model, out).params["energy_monitor"]

    return monitor_block


def test_the_plan_hands_its_provenance_to_the_monitor(planned):
    block = planned("a")
    assert block["code_commit"] == (provenance.code_version()["commit"] or "")
    assert block["code_dirty"] in ("true", "false", "")
    assert len(block["params_sha256"]) == 64


def test_the_plan_hash_ignores_the_run_directory_and_sees_the_seed(planned):
    assert planned("b")["params_sha256"] == planned("c")["params_sha256"]
    assert planned("d", seed=3)["params_sha256"] != planned("e")["params_sha256"]


def test_a_monitor_started_by_hand_reports_its_own_code():
    from ibev_energy.monitor.monitor_node import MonitorNodeParams as MonitorParams
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        sc = MonitorParams(run_dir=d).scenario()
    assert sc["code_commit"] == (provenance.code_version()["commit"] or "")
    assert sc["params_sha256"] == provenance.params_sha256(
        {k: v for k, v in sc.items() if k not in provenance.KEYS})
