"""A node loads its compiled kernels before the run, not in the run's first callback.

A process's first call of a numba kernel loads it (0.2-0.3 s each core; 0.7 s for the
first samples of a realtime run at 100 Hz before the nodes warmed up). Each loop node
steps a copy of its core when it is built (``warm_up`` in its node module). What this
checks, in a fresh process per case: after the node's warm-up, the steps a run makes
load no kernel signature that was not loaded already. Without the warm-up the same steps
do load some (the counter-example, so the check can fail).
"""

import json
import sys

import pytest

from ibev_msgs_py import procs

pytest.importorskip("numba")

SCRIPT = r"""
import json, math, sys
import numpy as np
from numba.core.registry import CPUDispatcher

def loaded():
    seen = {}
    for name, mod in list(sys.modules.items()):
        if name.startswith("ibev_") and mod is not None:
            for v in vars(mod).values():
                if isinstance(v, CPUDispatcher):
                    seen[id(v)] = len(v.signatures)
    return sum(seen.values())

part, kind, model, warm = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "1"
from ibev_plant.linearize import linearize
if part == "controller":
    from ibev_controller import node as mod
    lin = linearize(model)
    p = mod.ControllerNodeParams(linear_model_path="unused.json", controller=kind,
                                 i_max_a=700.0, k_c=1.0)
    core = mod.make_core(p, lin)
    if warm:
        mod.warm_up(core, lin.n_states, p.applied_input, p.k_c)
    def run():
        x = np.array(lin.x_op, dtype=float)  # writable, as a decoded state
        for k in range(3):
            r = 50.0 * k
            if p.applied_input:  # the node's plant/motor callback, then the law
                core.step(x, r, mod.applied_duty_of({"v_m_v": 40.0 * k, "v_b_v": 310.0}, p.k_c))
            else:
                core.step(x, r)
elif part == "estimator":
    from ibev_estimator import node as mod
    lin = linearize(model)
    p = mod.EstimatorNodeParams(linear_model_path="unused.json", kind=kind, k_c=1.0)
    proto = mod.make_core(p, lin)
    if warm:
        mod.warm_up(proto, p.applied_input, p.k_c)
    def run():
        est = proto.started_at(np.array(lin.x_op, dtype=float))
        y = (10.0, 5.0) if getattr(est, "measures_current", False) else 10.0
        for k in range(3):
            if k:  # applied-input kinds: the node's plant/motor callback gives the duty
                u = (mod.applied_duty_of({"v_m_v": 40.0 * k, "v_b_v": 310.0}, p.k_c)
                     if p.applied_input else 0.3)
                est.predict(u, est.dt_s)
            est.update(y)
elif part == "monitor":
    from ibev_energy.monitor.monitor_core import MonitorConfig, RunMonitor
    from ibev_energy.monitor.monitor_synth import SynthSpec, synthetic_run
    spec = SynthSpec(n_steps=60)
    mon = RunMonitor(MonitorConfig(rate_hz=spec.rate_hz, scenario={"plant": model},
                                   window_steps=20))
    mon.snapshot()  # the node builds one report at construction either way
    if warm:
        mon.warm_up()
    msgs = list(synthetic_run(spec))
    def run():
        for topic, msg in msgs:  # steps finalised as they leave the window
            mon.feed(topic, msg)
else:
    from ibev_plant import node as mod
    p = mod.PlantNodeParams(model=model)
    core = mod.make_plant(p)
    labels = mod.state_names_of(core)
    if warm:
        mod.warm_up(core, mod.output_kind_of(core), labels)
    def run():
        for u in (0.3, 0.4, 0.5):
            for _ in mod.sample_msgs(0, core.measure(), mod.output_kind_of(core), 1.0,
                                     labels, lambda: np.asarray(core.state_as(list(labels)))):
                pass
            core.step(u, grade_frac=0.0)
before = loaded()
run()
out = {"before": before, "after": loaded()}
if part == "monitor":
    from ibev_msgs_py.jsonio import json_safe
    out["report"] = json_safe(mon.report(complete=True))
print(json.dumps(out))
"""

CASES = [("controller", "lqi_ff", "IMK-1"), ("controller", "pi", "IMK-1"),
         ("controller", "lqi", "IMK-4"), ("estimator", "kalman_im", "IMK-1"),
         ("estimator", "luenberger4", "IMK-1"), ("estimator", "kalman_tv", "IMK-4"),
         ("plant", "-", "IMK-1"), ("plant", "-", "IMT-3"), ("monitor", "-", "IMK-1")]


def _loaded(part, kind, model, warm):
    res = procs.run([sys.executable, "-c", SCRIPT, part, kind, model, "1" if warm else "0"],
                    timeout_s=600.0)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("part,kind,model", CASES)
def test_a_warmed_up_core_loads_nothing_in_its_first_steps(part, kind, model):
    got = _loaded(part, kind, model, warm=True)
    assert got["before"] > 0, got  # the warm-up loaded the kernels
    assert got["after"] == got["before"], got


@pytest.mark.parametrize("part,kind,model", [CASES[0], CASES[3], CASES[6], CASES[8]])
def test_without_the_warm_up_the_first_steps_load_kernels(part, kind, model):
    got = _loaded(part, kind, model, warm=False)
    assert got["after"] > got["before"], got


def test_the_monitors_warm_up_leaves_its_report_as_it_was():
    """The monitor warms up on a copy of its core: the report of a run is the same."""
    warm = _loaded("monitor", "-", "IMK-1", warm=True)["report"]
    cold = _loaded("monitor", "-", "IMK-1", warm=False)["report"]
    assert warm["steps"] == 60 and warm["drive_quality"]["dq_steps"] == 60, warm
    assert warm == cold
