"""The disk cache of built set-ups: a hit gives the run a fresh build would give, every input
of the key misses when it changes, and a broken cache costs a build, never a run."""

import os
import pickle

import pytest

from ibev_energy.offline import setup_cache as SC
from ibev_energy.offline.runner import Scenario, run_scenario
from ibev_plant.params import DATA_DIR

LIION = DATA_DIR / "molina_itb3_liion.yaml"
#: Report fields that may differ between two runs of one scenario.
TIMING = ("wall_s",)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("IBEV_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("IBEV_SETUP_CACHE", raising=False)
    return tmp_path / "cache" / "setups"


def _same_report(a, b):
    keys = [k for k in a if k not in TIMING]
    assert [a[k] for k in keys] == [b[k] for k in keys]


@pytest.mark.parametrize("engine", ["fast", "reference"])
@pytest.mark.parametrize("scenario", [
    Scenario(model="IMK-1", cycle="flat", estimator="kalman_im", controller="lqi_ff"),
    Scenario(model="SMK-2", cycle="flat", estimator="luenberger4", noise=True, seed=3),
    Scenario(model="IMT-1", cycle="flat", estimator="kalman", controller="pi"),
], ids=["IMK-1", "SMK-2-noise", "IMT-1-pi"])
def test_a_hit_runs_bit_for_bit_like_a_build(cache, scenario, engine):
    fresh = run_scenario(scenario, engine=engine).report
    first = run_scenario(scenario, engine=engine, setup_cache=True).report
    assert len(list(cache.glob("*.pickle"))) == 1
    _, _, hit = SC.timed_setup(scenario)
    assert hit
    second = run_scenario(scenario, engine=engine, setup_cache=True).report
    _same_report(fresh, first)
    _same_report(fresh, second)


def test_a_hit_is_a_fresh_copy(cache):
    sc = Scenario(model="IMK-1", cycle="flat")
    a, _, _ = SC.timed_setup(sc)
    b, _, hit = SC.timed_setup(sc)
    c, _, _ = SC.timed_setup(sc)
    assert hit and b is not c and b.plant is not c.plant
    b.plant.x[:] = 0.0  # a run mutates its plant; the next hit must not see it
    assert (c.plant.x != 0.0).any()
    assert (a.plant.x == c.plant.x).all()


def test_every_input_of_the_key_changes_it(cache, tmp_path):
    base = Scenario(model="IMK-1", cycle="flat")
    k = SC.key(base)
    assert SC.key(Scenario(model="IMK-1", cycle="flat")) == k
    for other in (Scenario(model="IMK-3", cycle="flat"),
                  Scenario(model="IMK-1", cycle="nedc"),
                  Scenario(model="IMK-1", cycle="flat", estimator="luenberger5"),
                  Scenario(model="IMK-1", cycle="flat", seed=1, noise=True),
                  Scenario(model="IMK-1", cycle="flat", rate_hz=200.0),
                  Scenario(model="IMK-1", cycle="flat", overrides={"vehicle.c_rr": 0.011})):
        assert SC.key(other) != k, other
    # a vehicle file: its content counts, not its path
    copy = tmp_path / "copy.yaml"
    copy.write_bytes(LIION.read_bytes())
    assert SC.key(Scenario(model="IMK-1", cycle="flat", vehicle=str(copy))) == \
        SC.key(Scenario(model="IMK-1", cycle="flat", vehicle=str(LIION)))
    copy.write_text(LIION.read_text().replace("name: molina_itb3_liion", "name: other", 1))
    assert SC.key(Scenario(model="IMK-1", cycle="flat", vehicle=str(copy))) != \
        SC.key(Scenario(model="IMK-1", cycle="flat", vehicle=str(LIION)))
    # a cycle file: its bytes count
    cyc = tmp_path / "c.csv"
    cyc.write_text("time_s,speed_kmh\n0,0\n10,20\n20,0\n")
    k_cyc = SC.key(Scenario(model="IMK-1", cycle=str(cyc)))
    cyc.write_text("time_s,speed_kmh\n0,0\n10,25\n20,0\n")
    assert SC.key(Scenario(model="IMK-1", cycle=str(cyc))) != k_cyc


def test_an_edited_source_file_changes_the_code_part(tmp_path, monkeypatch):
    pkg = tmp_path / "probe_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("X = 1\n")
    (pkg / "__pycache__").mkdir()
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(SC, "PACKAGES", ("probe_pkg",))
    before = SC.code_fingerprint()
    (pkg / "__pycache__" / "junk.pyc").write_bytes(b"x")  # caches do not count
    assert SC.code_fingerprint() == before
    (pkg / "__init__.py").write_text("X = 2\n")  # same size, later mtime
    os.utime(pkg / "__init__.py", ns=(1, 10**18))
    assert SC.code_fingerprint() != before
    monkeypatch.setenv("IBEV_NO_NUMBA", "1")
    assert SC.code_fingerprint()["no_numba"] is True


def test_a_broken_file_costs_a_build_and_is_replaced(cache):
    sc = Scenario(model="IMK-1", cycle="flat")
    SC.timed_setup(sc)
    (path,) = cache.glob("*.pickle")
    path.write_bytes(path.read_bytes()[:100])  # cut short
    setup, _, hit = SC.timed_setup(sc)
    assert not hit and setup.n_steps > 0
    assert pickle.loads(path.read_bytes()).n_steps == setup.n_steps
    path.write_bytes(b"not a pickle")
    assert SC.timed_setup(sc)[2] is False


def test_an_unwritable_cache_still_runs(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("IBEV_CACHE_DIR", str(blocker))
    res = run_scenario(Scenario(model="IMK-1", cycle="flat"), engine="fast", setup_cache=True)
    assert res.report["steps"] > 0
    assert SC.store("k", res.setup) is False


def test_switched_off_nothing_is_written(cache, monkeypatch):
    monkeypatch.setenv("IBEV_SETUP_CACHE", "0")
    sc = Scenario(model="IMK-1", cycle="flat")
    assert SC.timed_setup(sc)[2] is False
    assert SC.timed_setup(sc)[2] is False
    assert not cache.exists()


def test_old_entries_go_first(cache, monkeypatch):
    monkeypatch.setattr(SC, "MAX_ENTRIES", 2)
    scs = [Scenario(model="IMK-1", cycle="flat", seed=s, noise=True) for s in range(3)]
    SC.timed_setup(scs[0])
    SC.timed_setup(scs[1])
    os.utime(cache / f"{SC.key(scs[1])}.pickle", ns=(1, 1))  # the least recently used
    SC.timed_setup(scs[0])  # a hit refreshes its entry
    SC.timed_setup(scs[2])
    left = {p.stem for p in cache.glob("*.pickle")}
    assert left == {SC.key(scs[0]), SC.key(scs[2])}


def test_the_report_keeps_the_given_vehicle_path(cache, tmp_path):
    copy = tmp_path / "same_vehicle.yaml"
    copy.write_bytes(LIION.read_bytes())
    run_scenario(Scenario(model="IMK-1", cycle="flat", vehicle=str(LIION)), engine="fast",
                 setup_cache=True)
    res = run_scenario(Scenario(model="IMK-1", cycle="flat", vehicle=str(copy)), engine="fast",
                       setup_cache=True)
    assert len(list(cache.glob("*.pickle"))) == 1  # the same vehicle: one entry, a hit
    assert res.setup.scenario.vehicle == str(copy)


def test_a_folder_others_may_write_is_not_read(cache):
    sc = Scenario(model="IMK-1", cycle="flat")
    SC.timed_setup(sc)
    assert SC.timed_setup(sc)[2] is True
    cache.chmod(0o777)
    try:
        assert SC.timed_setup(sc)[2] is False
    finally:
        cache.chmod(0o700)
    assert SC.timed_setup(sc)[2] is True
