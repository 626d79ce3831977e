"""Sweep spec files, vehicle parameter overrides and the run keys (no processes started)."""

import dataclasses
import shutil

import numpy as np
import pytest

from ibev_energy.offline import overrides as ov
from ibev_energy.offline.runner import Scenario, scenario_fields, vehicle_params
from ibev_energy.offline.sweep import code_identity, run_key
from ibev_energy.offline.sweep_spec import SpecError, load_spec, spec_from_dict, unit_sample
from ibev_plant.params import DATA_DIR, default_params

LIION = DATA_DIR / "molina_itb3_liion.yaml"


def _spec(tmp_path, doc):
    return spec_from_dict(doc, tmp_path)


def test_axes_nest_in_file_order_and_the_sample_is_fastest(tmp_path):
    sw = _spec(tmp_path, {
        "base": {"noise": True, "vehicle.c_rr": 0.012},
        "axes": {"model": ["IMK-1", "IMK-3"], "seed": "0-1",
                 "vehicle.m_v_kg": {"min": 600, "max": 900, "num": 3}},
        "sample": {"method": "lhs", "n": 2, "seed": 5,
                   "params": {"vehicle.c_d": {"min": 0.3, "max": 0.4}}}})
    assert len(sw.scenarios) == 2 * 2 * 3 * 2
    assert sw.param_names == ("vehicle.c_rr", "vehicle.m_v_kg", "vehicle.c_d")
    first, last = sw.scenarios[0], sw.scenarios[-1]
    assert (first.model, first.seed, dict(first.overrides)["vehicle.m_v_kg"]) == ("IMK-1", 0, 600.0)
    assert (last.model, last.seed, dict(last.overrides)["vehicle.m_v_kg"]) == ("IMK-3", 1, 900.0)
    assert dict(sw.scenarios[1].overrides)["vehicle.m_v_kg"] == 600.0  # sample point 2
    assert all(sc.noise and dict(sc.overrides)["vehicle.c_rr"] == 0.012 for sc in sw.scenarios)
    # the same file gives the same sweep
    assert _spec(tmp_path, {"axes": {"seed": [3, 1]}}).scenarios == \
        _spec(tmp_path, {"axes": {"seed": [3, 1]}}).scenarios


def test_latin_hypercube_fills_every_stratum_and_is_seeded():
    u = unit_sample("lhs", 10, 3, seed=4)
    assert u.shape == (10, 3) and np.all((u >= 0) & (u < 1))
    for j in range(3):
        assert sorted(np.floor(u[:, j] * 10).astype(int)) == list(range(10))
    assert np.array_equal(u, unit_sample("lhs", 10, 3, seed=4))
    assert not np.array_equal(u, unit_sample("lhs", 10, 3, seed=5))
    r = unit_sample("random", 50, 2, seed=0)
    assert r.shape == (50, 2) and np.all((r >= 0) & (r < 1))


def test_sampled_values_lie_in_their_ranges(tmp_path):
    sw = _spec(tmp_path, {"sample": {"method": "random", "n": 20, "seed": 1, "params": {
        "vehicle.m_v_kg": {"min": 600, "max": 900}, "motor.i_max_a": {"min": 500, "max": 700}}}})
    m = np.array([dict(sc.overrides)["vehicle.m_v_kg"] for sc in sw.scenarios])
    i = np.array([dict(sc.overrides)["motor.i_max_a"] for sc in sw.scenarios])
    assert np.all((m >= 600) & (m <= 900)) and np.all((i >= 500) & (i <= 700))


@pytest.mark.parametrize("doc,needle", [
    ({"axis": {}}, "axis: not accepted at the top level; accepted: base, axes, sample"),
    ({"axes": {"estimator": ["kalman", "ukf"]}},
     "axes.estimator[1]: 'ukf' is not accepted; accepted: kalman"),
    ({"axes": {"seed": "3-1"}}, "axes.seed: '3-1', accepted 'A-B' with 0 <= A <= B"),
    ({"axes": {"vehicle.m_v_kg": {"min": 600, "max": 900}}}, "grid keys num missing"),
    ({"axes": {"vehicle.m_v_kg": {"min": 600, "max": 900, "num": 0}}},
     "axes.vehicle.m_v_kg.num: 0, accepted an integer >= 1"),
    ({"axes": {"vehicle.m_v_kg": [600, 0.5]}},
     "vehicle.m_v_kg = 0.5 is outside the accepted range [1.0, 50000.0] kg"),
    ({"axes": {"model": []}}, "axes.model: empty list"),
    ({"axes": {"cycle": ["nedc", "nope"]}}, "axes.cycle[1]: unknown cycle 'nope'"),
    ({"base": {"seed": 1}, "axes": {"seed": [2]}}, "axes.seed: also in base"),
    ({"sample": {"method": "sobol", "n": 2, "params": {"vehicle.c_d": {"min": 0, "max": 1}}}},
     "sample.method: 'sobol' is not accepted; accepted: lhs, random"),
    ({"sample": {"n": 2, "params": {"model": {"min": 0, "max": 1}}}},
     "sample.params.model: not accepted"),
    ({"base": {"vehicle": "missing.yaml"}}, "base.vehicle: vehicle: file"),
    ({"axes": {"battery.a0_v": [60.0]}, "base": {"model": "IMK-2"}},
     "'battery.a0_v' is not a parameter of vehicle 'molina_itb3_leadacid'"),
    ({"axes": {"motor.i_max_a": [0.5]}}, "motor.i_max_a = 0.5 is outside the accepted range"),
    ({"axes": {"lqi_r": [1.0, -2.0]}},
     "axes.lqi_r[1]: lqi_r: -2.0, accepted a finite weight > 0 or None"),
    ({"base": {"lqi_q_int": "big"}}, "base.lqi_q_int"),
])
def test_bad_specs_name_the_key_and_what_is_accepted(tmp_path, doc, needle):
    with pytest.raises(SpecError) as exc:
        _spec(tmp_path, doc)
    assert needle in str(exc.value)


def test_spec_paths_are_relative_to_the_spec_file(tmp_path):
    (tmp_path / "cars").mkdir()
    shutil.copy(LIION, tmp_path / "cars" / "car.yaml")
    (tmp_path / "spec.yaml").write_text("base:\n  vehicle: cars/car.yaml\n")
    sw = load_spec(tmp_path / "spec.yaml")
    assert sw.scenarios[0].vehicle == str((tmp_path / "cars" / "car.yaml").resolve())
    with pytest.raises(SpecError) as exc:
        load_spec(tmp_path / "nope.yaml")
    assert "does not exist" in str(exc.value)


def test_a_vehicle_file_of_the_wrong_chemistry_is_refused(tmp_path):
    with pytest.raises(SpecError) as exc:
        _spec(tmp_path, {"base": {"vehicle": str(LIION)}, "axes": {"model": ["IMK-1", "IMK-2"]}})
    assert "run 1" in str(exc.value) and "needs a leadacid vehicle" in str(exc.value)


def test_overrides_are_revalidated_and_k_e_follows_k_t():
    base = default_params("liion")
    p = ov.apply(base, (("motor.k_t_nm_per_a", 0.09),))
    assert p.motor.k_t_nm_per_a == p.motor.k_e_vs_per_rad == 0.09
    assert base.motor.k_t_nm_per_a == 0.078  # frozen: the nominal set is untouched
    assert ov.apply(base, ()) is base
    q = ov.apply(base, (("battery.charge.i_charge_max_a", 80.0),))
    assert q.battery.charge.i_charge_max_a == 80.0
    assert "override" in q.notes["battery.charge.i_charge_max_a"]
    with pytest.raises(ValueError, match="battery.a1_v = 60.0 must exceed"):
        ov.apply(base, (("battery.a1_v", 60.0),))
    assert "motor.k_e_vs_per_rad" not in ov.accepted_names(base)
    assert "vehicle.m_v_kg" in ov.accepted_names(base)


def test_a_scenario_without_vehicle_hashes_as_before():
    sc = Scenario(model="IMK-1", cycle="flat")
    d = dataclasses.asdict(sc)
    for k in ("vehicle", "overrides", "design", "lqi_q_int", "lqi_r"):
        d.pop(k)
    assert scenario_fields(sc) == d
    # the counter-example: a weight given is part of the run's identity
    assert scenario_fields(Scenario(model="IMK-1", cycle="flat", lqi_r=1.0)) == dict(d, lqi_r=1.0)
    assert Scenario(overrides={"vehicle.m_v_kg": 800, "motor.i_max_a": 600}) == \
        Scenario(overrides=(("motor.i_max_a", 600.0), ("vehicle.m_v_kg", 800.0)))


def test_nominal_design_keeps_the_default_set_redesign_follows_the_vehicle():
    over = {"vehicle.m_v_kg": 900.0}
    d_re, p_re = vehicle_params(Scenario(overrides=over))
    d_no, p_no = vehicle_params(Scenario(overrides=over, design="nominal"))
    assert p_re == p_no and p_re.vehicle.m_v_kg == 900.0
    assert d_re.vehicle.m_v_kg == 900.0
    assert d_no == default_params("liion")


def test_run_keys_follow_content_not_paths(tmp_path):
    code = code_identity()
    copy = tmp_path / "same.yaml"
    shutil.copy(LIION, copy)
    a = run_key(Scenario(vehicle=str(LIION)), "fast", code)
    assert a == run_key(Scenario(vehicle=str(copy)), "fast", code)
    # the default file is the default set: the same run, however it is named
    assert a == run_key(Scenario(), "fast", code)
    assert a != run_key(Scenario(vehicle=str(LIION)), "reference", code)
    assert a != run_key(Scenario(vehicle=str(LIION)), "fast", dict(code, commit="other"))
    assert a != run_key(Scenario(vehicle=str(LIION), overrides={"vehicle.c_rr": 0.01}),
                        "fast", code)
    cyc = tmp_path / "c.csv"
    cyc.write_text("time_s,speed_kmh\n0,0\n5,20\n")
    k1 = run_key(Scenario(cycle=str(cyc)), "fast", code)
    cyc.write_text("time_s,speed_kmh\n0,0\n5,30\n")
    assert run_key(Scenario(cycle=str(cyc)), "fast", code) != k1


def test_controller_weights_are_axes_of_a_spec(tmp_path):
    sw = _spec(tmp_path, {"axes": {"lqi_r": [0.5, 2.0], "lqi_q_int": {"min": 1, "max": 4,
                                                                         "num": 2}}})
    assert [(sc.lqi_r, sc.lqi_q_int) for sc in sw.scenarios] == [
        (0.5, 1.0), (0.5, 4.0), (2.0, 1.0), (2.0, 4.0)]
    assert sw.param_names == ()  # scenario fields, not vehicle parameters


def test_a_sweeps_cached_keys_are_the_reference_keys_and_its_memo_stays_bounded():
    """run_key with a sweep's cache builds the canonical JSON from memoised vehicle parts:
    the same key as without it, for nominal, overridden, nominal-design and weighted runs;
    and the memo holds at most PLAIN_MEMO_MAX sets however many vehicles pass."""
    from ibev_energy.offline import scenario as scm
    code = code_identity()
    runs = [Scenario(model=m, cycle="nedc", seed=s) for m in ("IMK-1", "SMK-2", "IMK-2")
            for s in range(3)]
    runs += [Scenario(overrides={"vehicle.m_v_kg": 600.0 + i}, design=d,
                      lqi_r=None if i % 2 else 2.0)
             for i in range(scm.PLAIN_MEMO_MAX + 10) for d in ("redesign", "nominal")]
    cache = {}
    assert [run_key(sc, "fast", code, cache) for sc in runs] == \
        [run_key(sc, "fast", code) for sc in runs]
    assert len(cache["plain_params"]) == scm.PLAIN_MEMO_MAX  # 150+ distinct sets passed
    assert len(cache["plain_json"]) <= scm.PLAIN_MEMO_MAX
    # a nominal set stays shared: the same object for every run that uses it
    nominal = scm.vehicle_params(Scenario())[0]
    assert scm.plain_params(nominal, cache) is scm.plain_params(nominal, cache)
