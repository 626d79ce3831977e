"""Integration accuracy (sub-step halving), RK4 order, kernel signature and numba fallback."""

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from ibev_msgs_py import procs

from ibev_plant import kernels as K
from ibev_plant.integrate import Plant, n_substeps
from ibev_plant.models import SPEED_MODELS, make_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _profiles import run_flat_pi, run_open_loop  # noqa: E402


@pytest.mark.parametrize("name", SPEED_MODELS)
def test_halving_the_substep_changes_flat_battery_energy_below_0p1_percent(name):
    model = make_model(name)
    n = n_substeps(model, 0.01)
    e_a = run_flat_pi(model, n_sub=n).energy["E4_J"]
    e_b = run_flat_pi(model, n_sub=2 * n).energy["E4_J"]
    assert abs(e_a - e_b) < 1e-3 * abs(e_b)
    assert abs(e_a - e_b) < 1e-5 * abs(e_b)  # achieved


def test_rk4_is_fourth_order_on_smooth_motion():
    """Error of a smooth (limiter-free) cruise transient shrinks ~16x per halving."""
    model = make_model("IMK-1")
    lin_x = model.x0(15.0)
    p = model.p
    x = np.concatenate([lin_x, np.zeros(K.NQ)])
    ref = K.rk4_step(int(model.model_id), x, 0.33, 0.0, 1.0, 2000, p)
    errs = []
    for n in (5, 10, 20):
        got = K.rk4_step(int(model.model_id), x, 0.33, 0.0, 1.0, n, p)
        errs.append(abs(got[K.S.OMEGA_M] - ref[K.S.OMEGA_M]))
    assert errs[0] / errs[1] > 10.0 and errs[1] / errs[2] > 10.0


def test_rk4_step_signature_and_inplace_agree():
    model = make_model("IMK-3")
    x = np.concatenate([model.x0(5.0), np.zeros(K.NQ)])
    x_before = x.copy()
    out = K.rk4_step(int(model.model_id), x, 0.5, 0.01, 0.01, 5, model.p)
    np.testing.assert_array_equal(x, x_before)  # input untouched
    work = np.empty((6, x.size))
    K.rk4_step_inplace(int(model.model_id), x, 0.5, 0.01, 0.01, 5, model.p, work)
    np.testing.assert_array_equal(x, out)


def test_plant_is_exactly_the_kernel():
    model = make_model("IMK-2")
    plant = Plant(model, dt_s=0.01)
    x = plant.kernel_state
    for k in range(50):
        plant.step(0.8, 0.01)
        x = K.rk4_step(int(model.model_id), x, 0.8, 0.01, 0.01, plant.n_sub, model.p)
    np.testing.assert_array_equal(plant.kernel_state, x)


def test_pure_python_fallback_gives_the_same_numbers():
    code = (
        "import json, numpy as np\n"
        "from ibev_plant import kernels as K\n"
        "from ibev_plant.models import make_model\n"
        "from ibev_plant.integrate import Plant\n"
        "out = {'numba': K.HAVE_NUMBA}\n"
        "for name in ('SMK-2', 'IMK-1', 'IMK-4'):\n"
        "    pl = Plant(make_model(name), dt_s=0.01)\n"
        "    for k in range(40):\n"
        "        pl.step(1.0 if k < 20 else -0.2, 0.02)\n"
        "    out[name] = pl.kernel_state.tolist()\n"
        "print(json.dumps(out))\n"
    )
    env = dict(os.environ, IBEV_NO_NUMBA="1")
    res = procs.run([sys.executable, "-c", code], 600.0, env=env)
    assert res.returncode == 0, res.describe()
    py = json.loads(res.stdout)
    assert py["numba"] is False
    for name in ("SMK-2", "IMK-1", "IMK-4"):
        pl = Plant(make_model(name), dt_s=0.01)
        for k in range(40):
            pl.step(1.0 if k < 20 else -0.2, 0.02)
        np.testing.assert_allclose(pl.kernel_state, py[name], rtol=1e-10, atol=1e-9)


def test_step_clips_and_rejects_nan():
    plant = Plant(make_model("SMK-1"), dt_s=0.01)
    plant.step(5.0)
    assert plant.measure().u_c == 1.0
    with pytest.raises(ValueError, match=r"u_c = nan; accepted: a finite duty in \[-1, 1\]"):
        plant.step(float("nan"))


def test_open_loop_state_stays_finite_for_long_runs():
    plant = run_open_loop(make_model("IMK-4"), duration_s=60.0)
    assert np.all(np.isfinite(plant.kernel_state))
