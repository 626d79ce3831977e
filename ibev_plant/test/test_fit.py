"""The paper-fit parameter sets: they load, reproduce their residual table, and the fitting
core is deterministic and scale-free (reduced problems only; the full fit is a command)."""

import json
import math

import numpy as np
import pytest
import yaml

from ibev_plant import fit as F
from ibev_plant.linearize import linearize
from ibev_plant.params import (DATA_DIR, TAGS, available_params, default_params, named_params,
                               params_from_dict, with_overrides)

NAMES = (F.NAME_LIION, F.NAME_LEADACID)


@pytest.fixture(scope="module")
def report():
    return json.loads((DATA_DIR / f"{F.RESIDUALS_STEM}.json").read_text())


@pytest.fixture(scope="module")
def sets():
    return named_params(F.NAME_LIION), named_params(F.NAME_LEADACID)


def _close(a, b, rel=1e-6, abs_=1e-9):
    if isinstance(a, list):
        return all(_close(x, y, rel, abs_) for x, y in zip(a, b))
    return math.isclose(a, b, rel_tol=rel, abs_tol=abs_)


# ------------------------------------------------------------------------------------------
# The shipped files
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NAMES)
def test_fitted_set_loads_validates_and_tags_every_fitted_value(name):
    p = named_params(name)
    kind = "liion" if name == F.NAME_LIION else "leadacid"
    assert p.battery_kind == kind and p.name == name
    assert set(p.tags.values()) <= set(TAGS)
    fitted = {k for k, t in p.tags.items() if t == "fitted"}
    want = set()
    for fp in F.FREE_PARAMS:
        if fp.kind in (None, kind):
            want.add(f"{fp.section}.{fp.field}")
    assert fitted == want
    for key in fitted:
        assert "weighted least squares" in p.notes[key]
    # the printed facts still hold; k_t stays the printed value
    assert p.motor.k_t_nm_per_a == 0.078 == p.motor.k_e_vs_per_rad
    assert p.battery.v_nominal_v == 72.0 and p.battery.capacity_ah == 100.0
    assert p.rpm_per_kmh * 60.0 == pytest.approx(3000.0, rel=0.01)


def test_defaults_stay_the_molina_sets():
    assert default_params("liion").name == "molina_itb3_liion"
    assert default_params("leadacid").name == "molina_itb3_leadacid"
    assert set(NAMES) <= set(available_params())
    assert named_params("molina_itb3_liion") == default_params("liion")


def test_named_params_lists_the_accepted_names():
    with pytest.raises(ValueError, match=r"named_params: name = 'paper_fit'; accepted: "
                                         r"molina_itb3_leadacid, molina_itb3_liion, "
                                         r"paper_fit_leadacid, paper_fit_liion"):
        named_params("paper_fit")


def test_fitted_tag_without_source_is_refused():
    doc = yaml.safe_load((DATA_DIR / f"{F.NAME_LIION}.yaml").read_text())
    params_from_dict(doc)  # as shipped: fine
    del doc["motor"]["r_m_ohm"]["source"]
    with pytest.raises(ValueError, match=r"motor\.r_m_ohm: tag 'fitted' requires a 'source'"):
        params_from_dict(doc)
    doc = yaml.safe_load((DATA_DIR / "molina_itb3_liion.yaml").read_text())
    doc["motor"]["j_m_kgm2"] = {"value": 0.02, "tag": "fitted", "source": "  "}
    with pytest.raises(ValueError, match=r"motor\.j_m_kgm2: tag 'fitted' requires a 'source'"):
        params_from_dict(doc)


def test_linearizing_the_shipped_sets_reproduces_the_residual_table(report, sets):
    li, la = sets
    speed = report["op_speed_kmh"]
    assert F.operating_speed_kmh(li) == pytest.approx(speed, rel=1e-9)
    assert F.operating_speed_kmh(la) == pytest.approx(speed, rel=1e-9)  # shared mechanics
    for sig in report["op_signals"].values():
        assert sig["v_m_v"] == pytest.approx(F.V_OP_V, rel=1e-9)

    # a few features straight from linearize, independent of the feature extraction
    rows = {r["key"]: r for r in report["features"]}
    lin1 = linearize("IMK-1", li, speed)
    lin2 = linearize("IMK-2", la, speed)
    lin3 = linearize("IMK-3", li, speed)
    direct = {
        "IMK-1 a11": lin1.A[0, 0], "IMK-1 a22": lin1.A[1, 1],
        "IMK-1 a12*a21": lin1.A[0, 1] * lin1.A[1, 0], "IMK-1 i_m op": lin1.x_op[1],
        "IMK-1 V_c1 op": lin1.x_op[2], "IMK-1 a33": lin1.A[2, 2],
        "IMK-2 a22": lin2.A[1, 1], "IMK-2 a55": lin2.A[4, 4],
        "IMK-2 a25*a52": lin2.A[1, 4] * lin2.A[4, 1],
        "IMK-3 a11": lin3.A[0, 0], "IMK-3 a12*a21": lin3.A[0, 1] * lin3.A[1, 0],
        "IMK-3 a44": lin3.A[3, 3],
    }
    for key, val in direct.items():
        row = rows[key]
        assert _close(row["fitted"], float(val)), key
        assert row["residual"] == pytest.approx(math.log(val / row["printed"]), abs=1e-9), key

    # every row, through the extraction the fit used
    again = F.feature_table(li, la, report["weights"], speed)
    assert [r["key"] for r in again] == [r["key"] for r in report["features"]]
    for new, old in zip(again, report["features"]):
        assert _close(new["fitted"], old["fitted"]), new["key"]
        assert new["weight"] == old["weight"]
        if old["residual"] is None:
            assert new["residual"] is None
        else:
            assert new["residual"] == pytest.approx(old["residual"], rel=1e-6, abs=1e-8)
    # the fitted features stay within the residuals the table states (and the fit used some)
    used = [r for r in again if r["weight"] > 0.0]
    assert len(used) >= 40
    assert all(r["residual"] is not None and abs(r["residual"]) < 0.7 for r in used)


def test_flexible_substep_resolves_the_fastest_mode(report, sets):
    li, la = sets
    h = li.integration.substep_flexible_s
    assert h == la.integration.substep_flexible_s == report["substep_flexible_s"]
    speed = report["op_speed_kmh"]
    fastest = max(float(np.max(np.abs(np.linalg.eigvals(linearize(m, p, speed).A))))
                  for m, p in (("SMK-2", li), ("IMK-3", li), ("IMK-4", la)))
    assert fastest == pytest.approx(report["flexible_fastest_mode_per_s"], rel=1e-6)
    assert h * fastest <= 1.0


def test_markdown_table_lists_every_feature(report):
    md = (DATA_DIR / f"{F.RESIDUALS_STEM}.md").read_text()
    for row in report["features"]:
        assert f"| {row['key']} |" in md
    for name in report["params"]:
        assert f"`{name}`" in md
    assert "## Sensitivity to the weights" in md


# ------------------------------------------------------------------------------------------
# The fitting core (reduced problems)
# ------------------------------------------------------------------------------------------

# the motor block alone: R_m/L_m (a22), L_m (C_T B), J_m L_m (SMK-2 a12*a21); the rigid
# a12*a21 would also involve the vehicle mass, which the reduced problem holds fixed
_SIMPLE_KEYS = ("SMK-1 a22", "SMK-2 a22", "SMK-2 a12*a21", "SMT-1 C_T*B", "SMT-2 C_T*B")


def _reduced(features=None):
    cat = {f.key: f for f in F.feature_catalogue()}
    feats = [cat[k] for k in _SIMPLE_KEYS] if features is None else features
    free = [F.free_param(n) for n in ("motor.r_m_ohm", "motor.l_m_h", "motor.j_m_kgm2")]
    return feats, free


def test_fit_core_is_deterministic_on_a_reduced_problem():
    feats, free = _reduced()
    base = F.base_params()
    a = F.fit_parameters(features=feats, free=free, base=base)
    b = F.fit_parameters(features=feats, free=free, base=base)
    assert a.values == b.values  # bit-identical
    assert a.cost == b.cost and a.nfev == b.nfev and a.speed_kmh == b.speed_kmh
    assert a.determined_by == b.determined_by
    # the motor block of the simple models: L_m from C_T B, R_m/L_m from a22, J_m from a12*a21
    assert a.values["motor.l_m_h"] == pytest.approx(1.0 / 294.1, rel=1e-6)
    assert a.values["motor.r_m_ohm"] / a.values["motor.l_m_h"] == pytest.approx(3.65, rel=1e-6)
    assert a.values["motor.j_m_kgm2"] == pytest.approx(0.078 ** 2 * 294.1 / 8204.32, rel=1e-4)
    assert a.cost < 1e-12


def test_fit_core_recovers_known_constants_from_their_own_features():
    """Targets computed from a known set (the molina one) are met exactly by the fit."""
    base = F.base_params()
    truth = dict(zip(("motor.r_m_ohm", "motor.l_m_h", "motor.j_m_kgm2"), (0.0124, 0.0034, 0.02)))
    li_t, la_t = F.apply_values(truth, *base)
    speed = F.operating_speed_kmh(li_t)
    ours = F.our_systems(li_t, la_t, ("SMK-1", "SMK-2"), speed)
    cat = {f.key: f for f in F.feature_catalogue()}
    feats = []
    for k in _SIMPLE_KEYS:
        f = cat[k]
        target = F.feature_value(f, ours[f.model], ours=True)
        feats.append(F.Feature(f.key, f.model, f.kind, f.index, f.group, f.note,
                               printed_override=target))
    _, free = _reduced()
    res = F.fit_parameters(features=feats, free=free, base=base)
    for name, val in truth.items():
        assert res.values[name] == pytest.approx(val, rel=1e-6), name
    assert res.cost < 1e-14


def test_unknown_weight_group_is_named():
    feats, free = _reduced()
    with pytest.raises(ValueError, match=r"weights: unknown group\(s\) motors; accepted: motor, "):
        F.fit_parameters(features=feats, free=free, weights={"motors": 1.0})


# ------------------------------------------------------------------------------------------
# Scale-free features: a constructed counter-example
# ------------------------------------------------------------------------------------------

def _all_features(sys_, model):
    return {f.key: F.feature_value(f, sys_) for f in F.feature_catalogue() if f.model == model}


@pytest.mark.parametrize("model", ["IMK-1", "IMK-4", "SMK-2"])
def test_rescaling_the_states_leaves_the_features_unchanged(model):
    printed = F.printed_systems()[model]
    ours = F.our_systems(default_params("liion"), default_params("leadacid"), (model,),
                         60.0)[model]
    d = np.random.default_rng(7).uniform(1e-3, 1e3, size=printed.A.shape[0])
    for sys_ in (printed, ours):
        before = _all_features(sys_, model)
        after = _all_features(sys_.rescaled(d), model)
        cat = {f.key: f for f in F.feature_catalogue()}
        for key, v in before.items():
            if not cat[key].scale_free:
                continue
            if cat[key].kind == "eig":
                np.testing.assert_allclose(F._sorted_eigs(after[key]), F._sorted_eigs(v),
                                           rtol=1e-7, atol=1e-9)
            else:
                assert after[key] == pytest.approx(v, rel=1e-9, abs=1e-12), key
        # and the operating-point values are not scale-free (they are physical readings)
        ops = [k for k in before if cat[k].kind == "op" and before[k] != 0.0
               and math.isfinite(before[k])]
        assert all(after[k] != pytest.approx(before[k]) for k in ops)
        assert bool(ops) == (model != "SMK-2")  # the simple models print no operating point
    # the printed matrices themselves are a rescaled copy of nothing in particular: the
    # entries change under the rescaling while the features do not
    assert printed.rescaled(d).A[0, 1] != pytest.approx(printed.A[0, 1])


def test_changing_the_inertia_changes_a12_a21():
    """a12 a21 = -k_t k_e / (J_rig L_m): scaling the reflected inertia scales it inversely."""
    li = default_params("liion")
    la = default_params("leadacid")
    key = next(f for f in F.feature_catalogue() if f.key == "IMK-1 a12*a21")
    j0 = F.our_systems(li, la, ("IMK-1",), 60.0)["IMK-1"]
    heavy = with_overrides(li, vehicle={"m_v_kg": 2.0 * li.vehicle.m_v_kg})
    j1 = F.our_systems(heavy, la, ("IMK-1",), 60.0)["IMK-1"]
    from ibev_plant.params import pack_params
    from ibev_plant.kernels import P
    ratio = pack_params(heavy)[P.J_RIG] / pack_params(li)[P.J_RIG]
    assert F.feature_value(key, j1) == pytest.approx(F.feature_value(key, j0) / ratio, rel=1e-6)
    assert F.feature_value(key, j1) != pytest.approx(F.feature_value(key, j0), rel=0.1)


def test_eigenvalue_assignment_is_optimal_and_stable():
    p = np.array([-17.57, -5.9, -0.2 + 3j, -0.2 - 3j])
    f = np.array([-0.19 - 3.1j, -6.0, -0.21 + 2.9j, -17.0, -0.001])
    m, idx = F.match_eigenvalues(p, f)
    np.testing.assert_allclose(m, [-17.0, -6.0, -0.21 + 2.9j, -0.19 - 3.1j])
    assert 4 not in idx
    with pytest.raises(ValueError, match=r"5 printed vs 4 available"):
        F.match_eigenvalues(np.ones(5), np.ones(5), exclude=[0])
