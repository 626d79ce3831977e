"""Plausible ranges of assumed values in the parameter files (``range``, ``range_reason``)."""

import copy

import pytest
import yaml

from ibev_plant.params import DATA_DIR, load_params, params_from_dict


def _doc(kind="liion"):
    return yaml.safe_load((DATA_DIR / f"molina_itb3_{kind}.yaml").read_text())


@pytest.mark.parametrize("kind", ["liion", "leadacid"])
def test_shipped_ranges_contain_their_values_and_carry_reasons(kind):
    p = load_params(DATA_DIR / f"molina_itb3_{kind}.yaml")
    assert p.ranges, "the molina files range the values the ensemble samples"
    for name, (lo, hi, why) in p.ranges.items():
        obj = p
        for part in name.split("."):
            obj = getattr(obj, part)
        assert lo <= obj <= hi and lo < hi, name
        assert p.tags[name] == "assumed" and why.strip(), name


def test_files_without_ranges_load_as_before():
    doc = _doc()

    def strip(section):
        for entry in section.values():
            if isinstance(entry, dict) and "value" not in entry:
                strip(entry)  # battery.charge
            elif isinstance(entry, dict):
                entry.pop("range", None)
                entry.pop("range_reason", None)
    for sec in ("motor", "gear", "shaft", "vehicle", "battery", "integration"):
        strip(doc[sec])
    p = params_from_dict(doc)
    assert p.ranges == {}
    assert p == load_params(DATA_DIR / "molina_itb3_liion.yaml")  # ranges do not compare
    assert load_params(DATA_DIR / "paper_fit_liion.yaml").ranges == {}


@pytest.mark.parametrize("change, match", [
    ({"range": [800.0, 900.0]}, r"vehicle\.m_v_kg\.range = \[800, 900\] does not contain "
                                r"the value 700"),
    ({"range": [900.0, 600.0]}, r"vehicle\.m_v_kg\.range = \[900, 600\]: min > max"),
    ({"range": [600.0]}, r"vehicle\.m_v_kg\.range = \[600\.0\]; accepted \[lo, hi\]"),
    ({"range": ["a", 900]}, r"accepted \[lo, hi\], two finite numbers"),
    ({"range_reason": ""}, r"vehicle\.m_v_kg\.range: requires a 'range_reason'"),
    ({"range": [0.5, 900.0]}, r"vehicle\.m_v_kg\.range = \[0\.5, 900\] leaves the accepted "
                              r"range \[1\.0, 50000\.0\] kg"),
])
def test_bad_range_names_field_value_and_what_is_accepted(change, match):
    doc = _doc()
    doc["vehicle"]["m_v_kg"].update(change)
    with pytest.raises(ValueError, match=match):
        params_from_dict(doc)


def test_range_only_on_assumed_values_and_reason_needs_a_range():
    doc = _doc()
    doc["battery"]["capacity_ah"].update(range=[90.0, 110.0], range_reason="x")
    with pytest.raises(ValueError, match=r"battery\.capacity_ah\.range: given on a 'printed' "
                                         r"value; accepted only on 'assumed'"):
        params_from_dict(doc)
    doc = _doc()
    doc["vehicle"]["c_d"] = {k: v for k, v in doc["vehicle"]["c_d"].items() if k != "range"}
    with pytest.raises(ValueError, match=r"vehicle\.c_d\.range_reason: given without 'range'"):
        params_from_dict(copy.deepcopy(doc))


def test_a_range_on_the_inverter_model_is_refused():
    doc = _doc()
    doc["inverter_model"] = dict(doc["inverter_model"], range=[0, 1], range_reason="why")
    with pytest.raises(ValueError, match=r"top\.inverter_model\.range: not accepted here"):
        params_from_dict(doc)
