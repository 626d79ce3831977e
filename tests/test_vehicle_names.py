"""Vehicles by name: the catalogue's families and members, their resolution to parameter
files, and the refusal of an unknown name by ibev-sim and run_cycle.sh (exit 2, the names
listed, nothing started)."""

import json
from pathlib import Path

import pytest

from ibev_msgs_py import catalogue, procs
from ibev_plant.params import DATA_DIR, available_params, load_params, vehicle_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("family, model, member", [
    ("paper_fit", "IMK-2", "paper_fit_leadacid"), ("paper_fit", "IMK-3", "paper_fit_liion"),
    ("paper_fit", "SMK-2", "paper_fit_liion"),  # the simple models run on lithium-ion
    ("molina_itb3", "IMT-4", "molina_itb3_leadacid"),
    ("paper_fit_liion", "IMK-2", "paper_fit_liion"),  # a member is taken as named
])
def test_a_family_runs_its_member_of_the_plants_chemistry(family, model, member):
    assert catalogue.vehicle_member(family, model) == member
    path = vehicle_path(family, model)
    assert path == DATA_DIR / f"{member}.yaml"
    if family in catalogue.VEHICLE_FAMILIES:
        assert load_params(path).battery_kind == catalogue.chemistry_of(model)
    assert catalogue.vehicle_family(member) == member.rsplit("_", 1)[0]


def test_every_catalogue_member_is_a_shipped_parameter_set():
    members = [n for n in catalogue.VEHICLE_NAMES if n not in catalogue.VEHICLE_FAMILIES]
    assert set(members) == set(available_params())
    assert catalogue.DEFAULT_VEHICLE in catalogue.VEHICLE_FAMILIES


def test_a_file_path_is_accepted_and_an_unknown_name_lists_the_names(tmp_path):
    f = tmp_path / "car.yaml"
    f.write_text((DATA_DIR / "molina_itb3_liion.yaml").read_text())
    assert vehicle_path(str(f), "IMK-1") == f
    with pytest.raises(ValueError) as exc:
        vehicle_path("paper_fitt", "IMK-1")
    for name in catalogue.VEHICLE_NAMES:
        assert name in str(exc.value)


def test_ibev_sim_refuses_an_unknown_vehicle_with_the_names(capsys):
    from ibev_energy.offline import sim_cli

    rc = sim_cli.main(["--model", "IMK-2", "--cycle", "flat", "--vehicle", "nope", "--quiet"])
    err = capsys.readouterr()
    assert rc == 2
    assert "'nope'" in err.err and "paper_fit_leadacid" in err.err and "molina_itb3" in err.err
    assert err.out == ""  # no report: nothing ran


def test_ibev_sim_lists_the_vehicles(capsys):
    from ibev_energy.offline import sim_cli

    assert sim_cli.main(["--list-vehicles", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == list(catalogue.VEHICLE_NAMES)
    fam = {r["name"]: r for r in rows}["paper_fit"]
    assert fam["members"] == ["paper_fit_liion", "paper_fit_leadacid"]


@pytest.mark.slow
def test_ibev_sim_runs_a_family_member_by_name():
    """IMK-2 on paper_fit runs the lead-acid member: its report names that vehicle's
    parameters (the 25.6 kg drive covers more distance in 15 s than the 700 kg car)."""
    from ibev_energy.offline.runner import Scenario, run_scenario

    reps = {}
    for fam in catalogue.VEHICLE_FAMILIES:
        sc = Scenario(model="IMK-2", cycle="flat", estimator="none",
                      vehicle=str(vehicle_path(fam, "IMK-2")))
        reps[fam] = run_scenario(sc).report
    assert reps["paper_fit"]["distance_km"] > 1.3 * reps["molina_itb3"]["distance_km"]


@pytest.mark.slow
def test_run_cycle_refuses_an_unknown_vehicle_before_anything_starts(tmp_path):
    out = tmp_path / "run"
    res = procs.run(["bash", ROOT / "scripts/run_cycle.sh", "--vehicle", "nope", "--out", out],
                    300.0)
    assert res.returncode == 2, res.describe()
    assert "paper_fit_leadacid" in res.stderr and "--vehicle" in res.stderr
    assert not out.exists()  # refused before the run directory (and any node)


@pytest.mark.slow
def test_run_cycle_lists_the_vehicles():
    res = procs.run(["bash", ROOT / "scripts/run_cycle.sh", "--list-vehicles"], 300.0)
    assert res.returncode == 0, res.describe()
    for name in catalogue.VEHICLE_NAMES:
        assert name in res.stdout
