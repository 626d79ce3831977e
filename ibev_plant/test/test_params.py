"""Parameter files: facts the paper states, tags, and validation messages."""

import copy
import math

import pytest
import yaml

from ibev_plant.models import MODEL_NAMES, make_model
from ibev_plant.params import (DATA_DIR, TAGS, default_params, load_params, pack_params,
                               params_from_dict)


def _doc(kind="liion"):
    return yaml.safe_load((DATA_DIR / f"molina_itb3_{kind}.yaml").read_text())


@pytest.mark.parametrize("kind", ["liion", "leadacid"])
def test_paper_facts_hold(kind):
    p = default_params(kind)
    assert p.battery.v_nominal_v == 72.0
    assert p.battery.capacity_ah == 100.0
    assert p.motor.k_t_nm_per_a == 0.078
    assert p.rpm_per_kmh * 60.0 == pytest.approx(3000.0, rel=0.01)
    assert p.battery_kind == kind


@pytest.mark.parametrize("kind", ["liion", "leadacid"])
def test_every_value_is_tagged(kind):
    p = default_params(kind)
    assert p.tags, "no tags recorded"
    assert set(p.tags.values()) <= set(TAGS)
    for key, tag in p.tags.items():
        assert p.notes[key].strip(), f"{key} ({tag}) has no source/reason"
    # every numeric field of every section is tagged
    n_fields = sum(len(vars(getattr(p, s))) for s in ("motor", "gear", "shaft", "vehicle",
                                                      "integration"))
    n_fields += len(vars(p.battery)) - 1 + len(vars(p.battery.charge)) + 1  # + inverter_model
    assert len(p.tags) == n_fields


def test_config_symlinks_resolve_to_package_data():
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[2]
    for kind in ("liion", "leadacid"):
        link = root / "config" / f"molina_itb3_{kind}.yaml"
        assert link.is_symlink()
        assert link.resolve() == (DATA_DIR / f"molina_itb3_{kind}.yaml").resolve()
        assert load_params(link) == default_params(kind)


def test_missing_field_is_named():
    doc = _doc()
    del doc["motor"]["r_m_ohm"]
    with pytest.raises(ValueError, match=r"motor: missing field\(s\) r_m_ohm; required: k_t_nm_per_a"):
        params_from_dict(doc)


@pytest.mark.parametrize("section,name,value,pattern", [
    ("motor", "l_m_h", 5.0, r"motor\.l_m_h = 5\.0 is outside the accepted range \[1e-06, 1\.0\] H"),
    ("vehicle", "m_v_kg", -3.0, r"vehicle\.m_v_kg = -3\.0 is outside the accepted range \[1\.0, 50000\.0\] kg"),
    ("battery", "soc_initial_frac", 1.5, r"battery\.soc_initial_frac = 1\.5 is outside .*\[0\.0, 1\.0\] 1"),
    ("gear", "n_t", "four", r"gear\.n_t: expected a number in \[0\.1, 50\.0\]"),
])
def test_out_of_range_names_field_value_and_range(section, name, value, pattern):
    doc = _doc()
    doc[section][name]["value"] = value
    with pytest.raises((ValueError, TypeError), match=pattern):
        params_from_dict(doc)


def test_wrong_unit_scale_is_caught():
    """An inductance given in mH instead of H is out of range."""
    doc = _doc()
    doc["motor"]["l_m_h"]["value"] = 3.4  # mH by mistake
    with pytest.raises(ValueError, match=r"motor\.l_m_h = 3\.4"):
        params_from_dict(doc)


def test_unknown_field_and_bad_tags():
    doc = _doc()
    doc["motor"]["k_x"] = {"value": 1.0, "tag": "assumed", "reason": "x"}
    with pytest.raises(ValueError, match=r"motor: unknown field\(s\) k_x; accepted: k_t_nm_per_a"):
        params_from_dict(doc)
    doc = _doc()
    doc["motor"]["j_m_kgm2"]["tag"] = "guessed"
    with pytest.raises(ValueError, match=r"motor\.j_m_kgm2\.tag = 'guessed'; accepted: printed, derived, assumed"):
        params_from_dict(doc)
    doc = _doc()
    del doc["motor"]["j_m_kgm2"]["reason"]
    with pytest.raises(ValueError, match=r"motor\.j_m_kgm2: tag 'assumed' requires a 'reason'"):
        params_from_dict(doc)


def test_bad_kinds_list_accepted_values():
    doc = _doc()
    doc["battery_kind"] = "nimh"
    with pytest.raises(ValueError, match=r"battery_kind = 'nimh'; accepted: liion, leadacid"):
        params_from_dict(doc)
    doc = _doc()
    doc["inverter_model"]["value"] = "magic"
    with pytest.raises(ValueError, match=r"inverter_model = 'magic'; accepted: power_balance, paper_17"):
        params_from_dict(doc)


def test_k_e_must_equal_k_t():
    doc = _doc()
    doc["motor"]["k_e_vs_per_rad"]["value"] = 0.0128
    with pytest.raises(ValueError, match=r"motor\.k_e_vs_per_rad = 0\.0128 must equal motor\.k_t_nm_per_a"):
        params_from_dict(doc)


def test_unknown_model_name_lists_the_twelve():
    with pytest.raises(ValueError, match=r"model: 'IMK-9' is not accepted; accepted: SMK-1, SMK-2, IMK-1, "
                                         r"IMK-2, IMK-3, IMK-4, SMT-1, SMT-2, IMT-1, IMT-2, IMT-3, IMT-4"):
        make_model("IMK-9")
    assert len(MODEL_NAMES) == 12


def test_battery_kind_mismatch_fails():
    with pytest.raises(ValueError, match=r"IMK-2 needs a leadacid parameter set"):
        make_model("IMK-2", default_params("liion"))


def test_missing_file_named():
    with pytest.raises(FileNotFoundError, match=r"nowhere\.yaml"):
        load_params("/nonexistent/nowhere.yaml")


def test_pack_is_finite():
    for kind in ("liion", "leadacid"):
        p = pack_params(default_params(kind))
        assert all(math.isfinite(v) for v in p)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_every_model_builds_on_the_parameter_set_the_catalogue_gives(name):
    from ibev_msgs_py.catalogue import battery_of
    from ibev_plant.models import default_params_for
    model = make_model(name, default_params_for(name))
    assert model.battery == battery_of(name)
