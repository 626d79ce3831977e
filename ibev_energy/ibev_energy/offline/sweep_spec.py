"""The sweep spec file of ``ibev-sim --sweep --spec FILE.yaml``: which runs a sweep makes.

Example (every key optional)::

    base:                      # shared by every run
      controller: lqi
      noise: true
      vehicle: my_car.yaml     # a vehicle file (relative to this file); default: the
                               # plant model's own parameter set
      vehicle.c_rr: 0.012      # a vehicle parameter fixed for every run
    axes:                      # the grid: every combination, first key slowest
      model: [IMK-1, IMK-3]
      cycle: [nedc]
      seed: 0-3                # a list or A-B (inclusive)
      design: [redesign, nominal]
      vehicle.m_v_kg: {min: 600, max: 900, num: 4}   # num values from min to max
      motor.i_max_a: [500, 700]
    sample:                    # seeded points in a box: one more axis, the fastest
      method: lhs              # lhs (Latin hypercube) or random (uniform)
      n: 8
      seed: 1
      params:
        vehicle.c_d: {min: 0.30, max: 0.40}

Scenario keys (in ``base`` as one value, in ``axes`` as a list or grid): ``model``,
``plant``, ``cycle``, ``estimator``, ``controller``, ``noise``, ``seed``, ``rate_hz``,
``r_ww``, ``r_vv``, ``grade_frac``, ``vehicle``, ``design`` (:class:`ibev_energy.offline.runner.
Scenario`). Vehicle parameters are named ``section.field`` as in the vehicle file; the
file's derived values and computed properties are refused (:mod:`ibev_energy.offline.overrides`).

Everything is checked before a run starts; :class:`SpecError` names the key, the value and
what is accepted. The runs come out in a fixed order (axes nested in file order, then the
sample points), so the same file always gives the same sweep.
"""

from __future__ import annotations

import itertools
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ibev_energy.offline import overrides as ov
from ibev_energy.offline.scenario import (CONTROLLERS, DESIGNS, ESTIMATORS, MODELS, Scenario,
                                          vehicle_params)
from ibev_msgs_py import catalogue

TOP_KEYS = ("base", "axes", "sample")
SAMPLE_KEYS = ("method", "n", "seed", "params")
SAMPLE_METHODS = ("lhs", "random")
GRID_KEYS = ("min", "max", "num")
RANGE_KEYS = ("min", "max")
#: Scenario fields a spec may set, and which of them take a numeric grid.
SCENARIO_KEYS = ("model", "plant", "cycle", "estimator", "controller", "noise", "seed",
                 "rate_hz", "r_ww", "r_vv", "grade_frac", "vehicle", "design", "lqi_q_int",
                 "lqi_r")
NUMERIC_KEYS = ("rate_hz", "r_ww", "r_vv", "grade_frac", "lqi_q_int", "lqi_r")
#: Largest sweep a spec may describe (a typo in a grid should not plan a billion runs).
MAX_RUNS = 1_000_000


class SpecError(ValueError):
    """A spec that cannot be run; the message names the key and what is accepted."""


@dataclass(frozen=True)
class Sweep:
    """The runs of a sweep, in order, and the vehicle parameters it varies.

    Attributes
    ----------
    scenarios : tuple of Scenario
    param_names : tuple of str
        Overridden vehicle parameters (``base``, ``axes`` and ``sample`` order): one output
        column each.
    source : str
        Where the sweep came from (the spec path, or ``command line``).
    """

    scenarios: Tuple[Scenario, ...]
    param_names: Tuple[str, ...] = ()
    source: str = "command line"

    def __post_init__(self):
        if len(self.scenarios) == 0:
            raise SpecError(f"{self.source}: no runs; accepted at least one")


def _accepted_keys() -> str:
    return (", ".join(SCENARIO_KEYS) + ", or a vehicle parameter 'section.field' "
            "(e.g. vehicle.m_v_kg)")


def _is_param(key: str) -> bool:
    return "." in key


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(float(value)):
        raise SpecError(f"{where}: {value!r}, accepted a finite number")
    return float(value)


def _seeds(where: str, value: Any) -> List[int]:
    """A seed, a list of seeds or ``A-B`` (inclusive)."""
    if isinstance(value, str):
        try:
            lo, hi = (int(p) for p in value.split("-", 1))
        except ValueError:
            raise SpecError(f"{where}: {value!r}, accepted an integer >= 0, a list or "
                            f"'A-B' with A <= B") from None
        if not 0 <= lo <= hi:
            raise SpecError(f"{where}: {value!r}, accepted 'A-B' with 0 <= A <= B")
        return list(range(lo, hi + 1))
    items = value if isinstance(value, list) else [value]
    for i, s in enumerate(items):
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise SpecError(f"{where}[{i}]: {s!r}, accepted an integer >= 0")
    return list(items)


def _grid(where: str, raw: Mapping[str, Any]) -> List[float]:
    unknown = [k for k in raw if k not in GRID_KEYS]
    missing = [k for k in GRID_KEYS if k not in raw]
    if unknown or missing:
        raise SpecError(f"{where}: grid keys {', '.join(map(str, unknown or missing))} "
                        f"{'not accepted' if unknown else 'missing'}; accepted a list or "
                        f"{{min: A, max: B, num: N}}")
    lo, hi = _number(f"{where}.min", raw["min"]), _number(f"{where}.max", raw["max"])
    if lo > hi:
        raise SpecError(f"{where}: min {lo:g} > max {hi:g}; accepted min <= max")
    num = raw["num"]
    if isinstance(num, bool) or not isinstance(num, int) or num < 1:
        raise SpecError(f"{where}.num: {num!r}, accepted an integer >= 1")
    if num == 1 and lo != hi:
        raise SpecError(f"{where}.num: 1 with min {lo:g} != max {hi:g}; accepted num >= 2, "
                        f"or min == max")
    return [float(v) for v in np.linspace(lo, hi, num)]


def _values(where: str, key: str, raw: Any) -> List[Any]:
    """The values of one axis: a list, a scalar, a seed range or a numeric grid."""
    if key == "seed":
        return _seeds(where, raw)
    if isinstance(raw, Mapping):
        if key in NUMERIC_KEYS or _is_param(key):
            return _grid(where, raw)
        raise SpecError(f"{where}: {dict(raw)!r}, accepted a list of values (a grid "
                        f"{{min, max, num}} is for numbers)")
    values = raw if isinstance(raw, list) else [raw]
    if not values:
        raise SpecError(f"{where}: empty list; accepted at least one value")
    return list(values)


def _check_scenario_value(where: str, key: str, value: Any, spec_dir: Path) -> Any:
    """One scenario value checked (and a relative path resolved); returns the value."""
    if key in ("model", "plant"):
        if key == "plant" and value is None:
            return None
        _choice(where, value, MODELS)
    elif key == "estimator":
        _choice(where, value, ESTIMATORS)
    elif key == "controller":
        _choice(where, value, CONTROLLERS)
    elif key == "design":
        _choice(where, value, DESIGNS)
    elif key == "noise":
        if not isinstance(value, bool):
            raise SpecError(f"{where}: {value!r}, accepted true or false")
    elif key == "grade_frac" and value is None:
        return None
    elif key in NUMERIC_KEYS:
        value = _number(where, value)
    elif key == "cycle":
        value = _cycle(where, value, spec_dir)
    elif key == "vehicle":
        value = _vehicle(where, value, spec_dir)
    try:  # the range checks of the Scenario itself, with the key in front
        Scenario(**({key: value} if key != "plant" else {}))
    except ValueError as exc:
        raise SpecError(f"{where}: {exc}") from None
    return value


def _choice(where: str, value: Any, accepted: Sequence[str]) -> None:
    if value not in accepted:
        raise SpecError(f"{where}: {value!r} is not accepted; accepted: {', '.join(accepted)}")


def _relative_to(value: str, spec_dir: Path) -> str:
    p = Path(os.path.expanduser(value))
    return str(p if p.is_absolute() else (spec_dir / p).resolve())


def _cycle(where: str, value: Any, spec_dir: Path) -> str:
    from ibev_profiles.cycles import load_cycle, _looks_like_path
    if not isinstance(value, str) or not value.strip():
        raise SpecError(f"{where}: {value!r}, accepted a cycle name or a CSV path")
    if _looks_like_path(value) or (spec_dir / value).exists():
        value = _relative_to(value, spec_dir)
    try:
        load_cycle(value)
    except (ValueError, OSError) as exc:
        raise SpecError(f"{where}: {exc}") from None
    return value


def _vehicle(where: str, value: Any, spec_dir: Path) -> Optional[str]:
    if value is None:
        return None
    if not isinstance(value, str) or not value.strip():
        raise SpecError(f"{where}: {value!r}, accepted a vehicle file path")
    path = _relative_to(value, spec_dir)
    try:
        ov.load_vehicle(path)
    except (ValueError, OSError) as exc:
        raise SpecError(f"{where}: {exc}") from None
    return path


def _mapping(where: str, raw: Any) -> Mapping[str, Any]:
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise SpecError(f"{where}: {raw!r}, accepted a mapping of keys to values")
    for k in raw:
        if not isinstance(k, str):
            raise SpecError(f"{where}: key {k!r}, accepted {_accepted_keys()}")
    return raw


def _sample(where: str, raw: Any) -> Tuple[List[str], List[Dict[str, float]]]:
    """Names and points of the ``sample`` section (seeded, so the same file gives the same
    points on every machine)."""
    raw = _mapping(where, raw)
    if not raw:
        return [], []
    unknown = [k for k in raw if k not in SAMPLE_KEYS]
    if unknown:
        raise SpecError(f"{where}.{unknown[0]}: not accepted; accepted: {', '.join(SAMPLE_KEYS)}")
    method = raw.get("method", "lhs")
    _choice(f"{where}.method", method, SAMPLE_METHODS)
    n, seed = raw.get("n"), raw.get("seed", 0)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise SpecError(f"{where}.n: {n!r}, accepted an integer >= 1 (the number of points)")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SpecError(f"{where}.seed: {seed!r}, accepted an integer >= 0")
    params = _mapping(f"{where}.params", raw.get("params"))
    if not params:
        raise SpecError(f"{where}.params: missing; accepted a mapping of vehicle parameters "
                        f"to {{min: A, max: B}}")
    names, bounds = [], []
    for name, rng in params.items():
        w = f"{where}.params.{name}"
        if not _is_param(name):
            raise SpecError(f"{w}: not accepted; accepted vehicle parameters 'section.field' "
                            f"(scenario keys go in axes)")
        if not isinstance(rng, Mapping) or sorted(rng) != sorted(RANGE_KEYS):
            raise SpecError(f"{w}: {rng!r}, accepted {{min: A, max: B}}")
        lo, hi = _number(f"{w}.min", rng["min"]), _number(f"{w}.max", rng["max"])
        if lo > hi:
            raise SpecError(f"{w}: min {lo:g} > max {hi:g}; accepted min <= max")
        names.append(name)
        bounds.append((lo, hi))
    u = unit_sample(method, n, len(names), seed)
    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    pts = lo + u * (hi - lo)
    return names, [{nm: float(pts[i, j]) for j, nm in enumerate(names)} for i in range(n)]


def unit_sample(method: str, n: int, d: int, seed: int) -> np.ndarray:
    """``n`` points in the unit cube [0, 1)^d: ``random`` (independent uniform) or ``lhs``
    (Latin hypercube: each of the n equal strata of every coordinate holds one point)."""
    rng = np.random.default_rng(seed)
    if method == "random":
        return rng.random((n, d))
    u = np.empty((n, d))
    for j in range(d):
        u[:, j] = (rng.permutation(n) + rng.random(n)) / n
    return u


def load_spec(path, base: Optional[Scenario] = None) -> Sweep:
    """Read and check a spec file; the runs it describes.

    Parameters
    ----------
    path : path-like
    base : Scenario, optional
        Defaults under the spec's ``base`` (the command line's ``--engine`` does not enter;
        default: ``Scenario()``, IMK-1 on the flat cycle).

    Raises
    ------
    SpecError
        The first problem found, naming the file, the key and what is accepted.
    """
    import yaml
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"spec: file {str(path)!r} does not exist") from None
    except yaml.YAMLError as exc:
        raise SpecError(f"spec {path}: not YAML ({exc})".replace("\n", " ")) from None
    try:
        return spec_from_dict(doc, path.resolve().parent, base, source=str(path))
    except SpecError as exc:
        raise SpecError(f"spec {path}: {exc}") from None


def spec_from_dict(doc: Any, spec_dir: Path, base: Optional[Scenario] = None,
                   source: str = "spec") -> Sweep:
    """:func:`load_spec` on a parsed document (paths relative to ``spec_dir``)."""
    doc = _mapping("spec", doc)
    unknown = [k for k in doc if k not in TOP_KEYS]
    if unknown:
        raise SpecError(f"{unknown[0]}: not accepted at the top level; accepted: "
                        f"{', '.join(TOP_KEYS)}")
    base_raw = _mapping("base", doc.get("base"))
    axes_raw = _mapping("axes", doc.get("axes"))
    fields: Dict[str, Any] = {}
    fixed_params: Dict[str, float] = {}
    for key, value in base_raw.items():
        where = f"base.{key}"
        if _is_param(key):
            fixed_params[key] = _number(where, value)
        elif key in SCENARIO_KEYS:
            if key == "seed":
                seeds = _seeds(where, value)
                if len(seeds) != 1:
                    raise SpecError(f"{where}: {value!r}, accepted one seed (several: axes)")
                value = seeds[0]
            fields[key] = _check_scenario_value(where, key, value, spec_dir)
        else:
            raise SpecError(f"{where}: not accepted; accepted: {_accepted_keys()}")
    axes: List[Tuple[str, List[Any]]] = []
    for key, raw in axes_raw.items():
        where = f"axes.{key}"
        if not (_is_param(key) or key in SCENARIO_KEYS):
            raise SpecError(f"{where}: not accepted; accepted: {_accepted_keys()}")
        if key in base_raw:
            raise SpecError(f"{where}: also in base; accepted in one of base and axes")
        vals = _values(where, key, raw)
        if _is_param(key):
            vals = [_number(f"{where}[{i}]", v) for i, v in enumerate(vals)]
        else:
            vals = [_check_scenario_value(f"{where}[{i}]", key, v, spec_dir)
                    for i, v in enumerate(vals)]
        axes.append((key, vals))
    sample_names, points = _sample("sample", doc.get("sample"))
    for name in sample_names:
        if name in base_raw or name in axes_raw:
            other = "base" if name in base_raw else "axes"
            raise SpecError(f"sample.params.{name}: also in {other}; accepted in one of base, "
                            f"axes and sample")
    n_runs = math.prod(len(v) for _, v in axes) * max(1, len(points))
    if n_runs > MAX_RUNS:
        raise SpecError(f"axes: {n_runs} runs; accepted at most {MAX_RUNS}")
    param_names = tuple(fixed_params) + tuple(k for k, _ in axes if _is_param(k)) \
        + tuple(sample_names)
    start = base or Scenario()
    try:
        start = replace(start, **fields)
    except ValueError as exc:
        raise SpecError(f"base: {exc}") from None
    keys = [k for k, _ in axes]
    scenarios: List[Scenario] = []
    for combo in itertools.product(*(v for _, v in axes)):
        for point in (points or [{}]):
            sc_fields, params = {}, dict(fixed_params)
            for k, v in zip(keys, combo):
                (params if _is_param(k) else sc_fields)[k] = v
            params.update(point)
            if "model" in sc_fields:
                sc_fields["design_model"] = None
            try:
                sc = replace(start, overrides=tuple(params.items()), **sc_fields)
            except ValueError as exc:
                raise SpecError(f"run {len(scenarios)} ({_describe(sc_fields, params)}): "
                                f"{exc}") from None
            scenarios.append(sc)
    _check_params(scenarios, param_names, fixed_params, axes, sample_names)
    return Sweep(scenarios=tuple(scenarios), param_names=param_names, source=source)


def _describe(fields: Mapping[str, Any], params: Mapping[str, float]) -> str:
    parts = [f"{k}={v}" for k, v in fields.items() if k != "design_model"]
    parts += [f"{k}={v:g}" for k, v in params.items()]
    return ", ".join(parts) or "base"


def _where_of(name: str, fixed, axes, sample_names) -> str:
    if name in fixed:
        return f"base.{name}"
    if name in sample_names:
        return f"sample.params.{name}"
    return f"axes.{name}"


def _check_params(scenarios: Sequence[Scenario], names: Sequence[str], fixed, axes,
                  sample_names) -> None:
    """Every parameter name accepted on every vehicle it is applied to, then every run's
    vehicle resolved (ranges and cross-field checks), before anything runs."""
    from ibev_energy.offline.scenario import _default_set  # the sets a run without a file uses
    bases: Dict[Tuple[Optional[str], str], Any] = {}
    for sc in scenarios:
        dm, pl = sc.resolved()
        roles = [pl] + ([dm] if sc.design == "redesign" else [])
        for model in roles:
            if sc.vehicle is not None:
                key = (sc.vehicle, "")
                if key not in bases:
                    bases[key] = ov.load_vehicle(sc.vehicle)
            else:
                kind = catalogue.chemistry_of(model)
                bases.setdefault((None, kind), _default_set(kind))
    for name in names:  # named by the key that gave it, before any run is described
        where = _where_of(name, fixed, axes, sample_names)
        for params in bases.values():
            try:
                ov.check_name(name, params, where)
            except ValueError as exc:
                raise SpecError(str(exc)) from None
    for i, sc in enumerate(scenarios):
        try:
            vehicle_params(sc)
        except (ValueError, OSError) as exc:
            raise SpecError(f"run {i} ({sc.label()}): {exc}") from None


def cli_sweep(base: Scenario, models: Sequence[str], cycles: Sequence[str],
              estimators: Sequence[str], seeds: Sequence[int]) -> Sweep:
    """The sweep of the command line's axes (models x cycles x estimators x seeds, seeds
    fastest) on ``base``; its vehicle file (if any) checked like a spec's."""
    for label, seq in (("models", models), ("cycles", cycles), ("estimators", estimators),
                       ("seeds", seeds)):
        if len(seq) == 0:
            raise SpecError(f"--{label}: empty list, accepted at least one value")
    for c in dict.fromkeys(cycles):
        _cycle("--cycles", c, Path.cwd())
    out = []
    for m, c, e, s in itertools.product(models, cycles, estimators, seeds):
        out.append(replace(base, model=m, design_model=None, cycle=c, estimator=e, seed=int(s)))
    for i, sc in enumerate(out):
        try:
            vehicle_params(sc)
        except (ValueError, OSError) as exc:
            raise SpecError(f"run {i} ({sc.label()}): {exc}") from None
    return Sweep(scenarios=tuple(out))
