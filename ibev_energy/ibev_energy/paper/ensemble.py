"""The paper's claims across plausible vehicles: ``ibev-reproduce --ensemble N``.

The vehicle family's parameter files give some ``assumed`` values a plausible range
(``range: [lo, hi]`` with a ``range_reason``, :mod:`ibev_plant.params`). The ensemble draws
``N`` points in the unit cube of those parameters (seeded, Latin hypercube or uniform:
:func:`ibev_energy.offline.sweep_spec.unit_sample`); coordinate ``u`` of a parameter becomes
``lo + u (hi - lo)`` in the member files that range it, so the lithium-ion and lead-acid
cars of one point are the same car with its own battery: the vehicle, motor, gear and shaft
parameters are shared, and each battery parameter is a dimension per battery kind (the
lead-acid pack's charge acceptance does not follow the lithium-ion pack's). Each point runs
the Table 2 runs the claims section uses (:func:`ibev_energy.paper.runs.plan`) as one sweep
(:func:`ibev_energy.offline.sweep.run_sweep`: Dask, resumable, rows in grid order, parameters
overridden by name through :mod:`ibev_energy.offline.overrides`), and
:func:`ibev_energy.paper.claims.section_claims` gives each point's verdicts with the report's own
significance rule.

Per claim: the fraction of points where it holds (and holds at least in direction), with a
Wilson score interval, and the Spearman rank correlation of every sampled parameter with
the claim's effect size (our "% less"); the parameters with the largest ``|rho|`` are its
drivers. The points are drawn in this process, so they do not depend on the workers.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ibev_msgs_py import catalogue

from ibev_energy.offline import overrides as ov
from ibev_energy.paper import verdict as rv

#: Sampling methods (:func:`ibev_energy.offline.sweep_spec.unit_sample`).
METHODS = ("lhs", "random")
#: Where the significance floor of each point comes from: the nominal vehicle's
#: halved-sub-step runs (``nominal``) or the point's own (``each``, twice the runs).
FLOOR_MODES = ("nominal", "each")
DEFAULT_N = 32
DEFAULT_SEED = 0
CONFIDENCE = 0.95
#: Drivers named per claim (largest |Spearman rho| first).
TOP_DRIVERS = 3
#: Verdicts of ``claim_verdict_measured`` that count as "holds" / "holds in direction".
HOLDS = ("holds",)
DIRECTION = ("holds", "holds in direction only")
#: Claims (section 4 of the report) with their rows in ``section_claims``'s data.
CLAIM_INDICES = ("J1", "J2", "J3", "J4", "E4_Wh")
EXTRA_CLAIMS = ("flexible_vs_rigid_conclusion", "soc_leadacid_faster")
#: The claims drawn against their top driver (the physical energy and the two extras).
DRIVER_PLOT_CLAIMS = ("flexible_vs_rigid_SMK/E4_Wh", "flexible_vs_rigid_IMK/E4_Wh",
                      "liion_vs_leadacid/E4_Wh", "ibev_vs_simple/E4_Wh",
                      "flexible_vs_rigid_conclusion", "soc_leadacid_faster")
RUNS_DIR = "ensemble_runs"


@dataclass(frozen=True)
class Dimension:
    """One sampled parameter: its name and, per battery kind of the family, the range.

    Attributes
    ----------
    name : str
        ``section.field`` as in the parameter file.
    bounds : tuple of (str, float, float, float)
        ``(battery_kind, lo, hi, nominal)`` for each member file that ranges the parameter.
    reason : str
        The range's reason (the members' reasons joined when they differ).
    """

    name: str
    bounds: Tuple[Tuple[str, float, float, float], ...]
    reason: str

    @property
    def label(self) -> str:
        """The name, with the battery kind for a battery parameter (one dimension each)."""
        if self.name.startswith("battery.") and len(self.bounds) == 1:
            return f"{self.name}[{self.bounds[0][0]}]"
        return self.name

    def value(self, u: float, kind: str) -> Optional[float]:
        """The parameter at unit coordinate ``u`` on a ``kind`` vehicle (None: not ranged)."""
        for k, lo, hi, _nom in self.bounds:
            if k == kind:
                return float(lo + u * (hi - lo))
        return None


@dataclass(frozen=True)
class EnsembleConfig:
    """What ``--ensemble`` runs.

    Attributes
    ----------
    n : int
        Number of sampled vehicles (>= 1).
    seed : int
        Seed of the sample (printed in the report).
    method : {"lhs", "random"}
    profiles : tuple of str
        Report profiles each vehicle runs (``runs.PROFILES``).
    vehicle : str
        The vehicle family sampled around (its member files carry the ranges).
    params : tuple of str or None
        Sample only these parameters (default: every ranged one).
    ranges : tuple of (str, float, float)
        Ranges from the command line, replacing a file's (or ranging an assumed value the
        file does not range).
    floor : {"nominal", "each"}
    scheduler : str or None
        ``tcp://HOST:PORT`` of a Dask scheduler (default: a local cluster of ``jobs``).
    jobs : int
    """

    n: int = DEFAULT_N
    seed: int = DEFAULT_SEED
    method: str = "lhs"
    profiles: Tuple[str, ...] = ("flat", "nedc", "wltp")
    vehicle: str = catalogue.DEFAULT_VEHICLE
    params: Optional[Tuple[str, ...]] = None
    ranges: Tuple[Tuple[str, float, float], ...] = ()
    floor: str = "nominal"
    scheduler: Optional[str] = None
    jobs: int = 2

    def __post_init__(self):
        from ibev_energy.paper.runs import PROFILES
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 1:
            raise ValueError(f"--ensemble: {self.n!r}, accepted an integer >= 1 (the number "
                             f"of sampled vehicles)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--ensemble-seed: {self.seed!r}, accepted an integer >= 0")
        catalogue.accepted("--ensemble-method", self.method, METHODS)
        catalogue.accepted("--ensemble-floor", self.floor, FLOOR_MODES)
        catalogue.accepted("--ensemble vehicle", self.vehicle, catalogue.VEHICLE_FAMILIES)
        bad = [p for p in self.profiles if p not in PROFILES]
        if bad or not self.profiles:
            raise ValueError(f"--ensemble-profiles: {list(self.profiles)!r}; accepted a "
                             f"non-empty subset of {', '.join(PROFILES)}")
        if isinstance(self.jobs, bool) or not isinstance(self.jobs, int) or self.jobs < 1:
            raise ValueError(f"--jobs: {self.jobs!r}, accepted an integer >= 1")
        for name, lo, hi in self.ranges:
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"--ensemble-range {name}: [{lo}, {hi}], accepted finite "
                                 f"numbers")
            if lo > hi:
                raise ValueError(f"--ensemble-range {name}={lo:g}:{hi:g}: min {lo:g} > max "
                                 f"{hi:g}; accepted min <= max")


def parse_range(text: str) -> Tuple[str, float, float]:
    """``NAME=LO:HI`` (the ``--ensemble-range`` option) as ``(name, lo, hi)``."""
    try:
        name, span = text.split("=", 1)
        lo_s, hi_s = span.split(":", 1)
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise ValueError(f"--ensemble-range: {text!r}, accepted NAME=LO:HI "
                         f"(e.g. vehicle.m_v_kg=600:850)") from None
    name = name.strip()
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"--ensemble-range {name}: {text!r}, accepted finite LO and HI")
    if lo > hi:
        raise ValueError(f"--ensemble-range {name}={lo:g}:{hi:g}: min {lo:g} > max {hi:g}; "
                         f"accepted min <= max")
    return name, lo, hi


# ------------------------------------------------------------------------------ the space
def family_sets(vehicle: str) -> Dict[str, Tuple[str, Any]]:
    """``{battery_kind: (path, params)}``: the member files of a vehicle family."""
    from ibev_plant.params import vehicle_path

    out: Dict[str, Tuple[str, Any]] = {}
    for model in catalogue.SPEED_MODELS:
        path = str(vehicle_path(vehicle, catalogue.plant_of(model)))
        params = ov.load_vehicle(path)
        out.setdefault(params.battery_kind, (path, params))
    return out


def _field_range(params, name: str) -> Tuple[float, float]:
    """The accepted range of a field (its dataclass metadata)."""
    from dataclasses import fields
    *path, leaf = name.split(".")
    obj = params
    for part in path:
        obj = getattr(obj, part)
    meta = next(f.metadata for f in fields(obj) if f.name == leaf)
    return meta.get("range", (-math.inf, math.inf))


def _nominal(params, name: str) -> float:
    obj = params
    for part in name.split("."):
        obj = getattr(obj, part)
    return float(obj)


def dimensions(sets: Mapping[str, Tuple[str, Any]], names: Optional[Sequence[str]] = None,
               cli_ranges: Sequence[Tuple[str, float, float]] = ()) -> Tuple[Dimension, ...]:
    """The sampled parameters of a family, in file order.

    Parameters
    ----------
    sets : mapping
        :func:`family_sets`.
    names : sequence of str, optional
        Only these (each must have a range in a file or on the command line).
    cli_ranges : sequence of (name, lo, hi)
        Command-line ranges; they replace the files' ranges of that name.

    Raises
    ------
    ValueError
        An unknown, derived or unranged name, a range with min > max, outside the field's
        accepted range or not containing the nominal value; the message names the value
        and what is accepted.
    """
    cli = {}
    for name, lo, hi in cli_ranges:
        if lo > hi:
            raise ValueError(f"--ensemble-range {name}={lo:g}:{hi:g}: min {lo:g} > max "
                             f"{hi:g}; accepted min <= max")
        if name in cli:
            raise ValueError(f"--ensemble-range {name}: given twice; accepted once")
        if name.startswith("integration."):
            raise ValueError(f"--ensemble-range {name}: a numerical setting (the floor runs "
                             f"halve it), not a vehicle parameter; accepted a vehicle, motor, "
                             f"gear, shaft or battery parameter")
        holders = [p for _path, p in sets.values() if name in p.tags]
        if not holders:
            params = next(iter(sets.values()))[1]
            ov.check_name(name, params, "--ensemble-range")  # raises with the names
        for params in holders:
            ov.check_name(name, params, "--ensemble-range")
            a, b = _field_range(params, name)
            nom = _nominal(params, name)
            if not (a <= lo and hi <= b):
                raise ValueError(f"--ensemble-range {name}={lo:g}:{hi:g}: outside the accepted "
                                 f"range [{a}, {b}] of {params.name}")
            if not lo <= nom <= hi:
                raise ValueError(f"--ensemble-range {name}={lo:g}:{hi:g}: does not contain "
                                 f"the value {nom:g} of {params.name}; accepted lo <= value "
                                 f"<= hi")
        cli[name] = (lo, hi)
    order: List[str] = []
    for _path, params in sets.values():
        for name in list(params.ranges) + list(cli):
            if name not in order:
                order.append(name)
    if names is not None:
        for name in names:
            if name not in order:
                accepted = ", ".join(order) or "none (no file ranges a value)"
                raise ValueError(f"--ensemble-params: {name!r} has no range in the "
                                 f"{', '.join(p.name for _x, p in sets.values())} files or "
                                 f"on the command line; accepted: {accepted}")
        if len(set(names)) != len(names):
            raise ValueError(f"--ensemble-params: {list(names)!r} names a parameter twice")
        order = [n for n in order if n in names]
    if not order:
        raise ValueError("--ensemble: the vehicle files range no value (range: [lo, hi]); "
                         "accepted a family whose files do, or --ensemble-range NAME=LO:HI")
    dims = []
    for name in order:
        bounds, reasons = [], []
        for kind, (_path, params) in sets.items():
            if name in cli and name in params.tags:
                lo, hi = cli[name]
                why = "command line"
            elif name in params.ranges:
                lo, hi, why = params.ranges[name]
            else:
                continue
            bounds.append((kind, float(lo), float(hi), _nominal(params, name)))
            reasons.append(why)
        if name.startswith("battery."):  # two packs: independent properties
            dims += [Dimension(name, (b,), why) for b, why in zip(bounds, reasons)]
        else:
            dims.append(Dimension(name, tuple(bounds), "; ".join(dict.fromkeys(reasons))))
    return tuple(dims)


def sample(dims: Sequence[Dimension], n: int, seed: int, method: str = "lhs") -> np.ndarray:
    """``(n, len(dims))`` unit coordinates: the same for a seed on any machine and any
    number of workers (drawn here, before anything is distributed)."""
    from ibev_energy.offline.sweep_spec import unit_sample
    return unit_sample(method, int(n), len(dims), int(seed))


def point_overrides(dims: Sequence[Dimension], u_row: Sequence[float],
                    kind: str) -> Dict[str, float]:
    """The overrides of one sampled point on a ``kind`` vehicle (ranged dimensions only)."""
    out = {}
    for d, u in zip(dims, u_row):
        v = d.value(float(u), kind)
        if v is not None:
            out[d.name] = v
    return out


# ------------------------------------------------------------------------------ the runs
@dataclass(frozen=True)
class PlannedRun:
    """One run of the ensemble: the point (-1: the nominal vehicle), its report key
    (``t2/flat/IMK-1``, ``floor/...``) and the scenario."""

    point: int
    key: str
    scenario: Any


def plan_runs(config: EnsembleConfig, dims: Sequence[Dimension], u: np.ndarray,
              with_nominal: bool = True) -> List[PlannedRun]:
    """The runs: per point the report's Table 2 runs (and their floor runs when
    ``config.floor == "each"``); with ``with_nominal`` the nominal vehicle's Table 2 and
    floor runs first (the floors of ``floor="nominal"`` and the nominal effect)."""
    from ibev_energy.paper.runs import plan, resolve_cycle
    from ibev_energy.offline.runner import Scenario

    jobs = [j for j in plan(config.profiles, [config.vehicle])
            if j.group in ("table2", "floor")]
    prefix = f"{config.vehicle}/"
    kinds: Dict[str, str] = {}
    cycles: Dict[str, str] = {}

    def kind_of(job) -> str:
        path = job.fields["vehicle"]
        if path not in kinds:
            kinds[path] = ov.load_vehicle(path).battery_kind
        return kinds[path]

    def scenario(job, extra: Mapping[str, float]):
        f = dict(job.fields)
        prof = f.pop("profile")
        if prof not in cycles:
            cycles[prof] = resolve_cycle(prof)
        given = dict(f.pop("overrides", ()))  # a floor run's halved sub-steps
        given.update(extra)
        return Scenario(cycle=cycles[prof], overrides=tuple(given.items()), **f)

    out: List[PlannedRun] = []
    order = sorted(jobs, key=lambda j: j.key)  # a fixed grid order
    if with_nominal:
        out += [PlannedRun(-1, j.key[len(prefix):], scenario(j, {})) for j in order]
    for i in range(u.shape[0]):
        for j in order:
            if j.group == "floor" and config.floor != "each":
                continue
            extra = point_overrides(dims, u[i], kind_of(j))
            out.append(PlannedRun(i, j.key[len(prefix):], scenario(j, extra)))
    return out


def _job_result(key: str, row: Mapping[str, Any]):
    from ibev_energy.paper.runs import JobResult
    err = row.get("error") or ""
    return JobResult(key, key.split("/", 1)[0], {}, not err, dict(row) if not err else {},
                     error=err)


def execute(runs: Sequence[PlannedRun], out_dir: str, config: EnsembleConfig,
            quiet: bool = False, progress: Optional[bool] = None) -> List[Dict[str, Any]]:
    """Run ``runs`` as one sweep in ``out_dir`` (resumed when it holds a journal); the
    rows in the order of ``runs``."""
    from ibev_energy.offline.sweep import run_sweep

    names: List[str] = []
    for r in runs:
        for k, _v in r.scenario.overrides:
            if k not in names:
                names.append(k)
    return run_sweep([r.scenario for r in runs], out_dir,
                     jobs=None if config.scheduler else config.jobs,
                     scheduler=config.scheduler, quiet=quiet, param_names=names,
                     progress=progress)


# ------------------------------------------------------------------------------ outcomes
def claim_outcomes(claims: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """``{claim id: {effect_pct, verdict, paper_pct}}`` from ``section_claims``'s data.

    Claim ids: ``<comparison>/<index>`` for the four comparisons and five indices, and the
    two further printed percentages by name.
    """
    from ibev_energy.paper.claims import CLAIM_SETS

    out: Dict[str, Dict[str, Any]] = {}
    for cname in CLAIM_SETS:
        for j in CLAIM_INDICES:
            e = claims.get(cname, {}).get("indices", {}).get(j, {})
            out[f"{cname}/{j}"] = {"effect_pct": _finite(e.get("ours_pct", {}).get("all")),
                                   "verdict": e.get("verdict", rv.NOT_AVAILABLE),
                                   "paper_pct": e.get("paper_pct")}
    for cname in EXTRA_CLAIMS:
        e = claims.get(cname, {})
        out[cname] = {"effect_pct": _finite(e.get("ours_pct")),
                      "verdict": e.get("verdict", rv.NOT_AVAILABLE),
                      "paper_pct": e.get("paper_pct")}
    return out


def _finite(v: Any) -> Optional[float]:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def point_claims(results: Mapping[str, Any], profiles: Sequence[str],
                 floors: Optional[dict] = None) -> Dict[str, Dict[str, Any]]:
    """The claim outcomes of one vehicle from its runs (``t2/...``, and ``floor/...`` when
    ``floors`` is None), by the report's own rules (:func:`claims.section_claims`)."""
    from ibev_energy.paper.claims import section_claims
    from ibev_energy.paper.floors import numerical_floors

    floors = floors if floors is not None else numerical_floors(dict(results), profiles)
    return claim_outcomes(section_claims(dict(results), profiles, floors)["data"])


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> Tuple[float, float]:
    """Wilson score interval of a binomial proportion ``k / n`` (NaN, NaN for n = 0).

    ``(p + z^2/2n -+ z sqrt(p (1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``z`` the two-sided
    normal quantile of ``confidence``; it stays inside [0, 1] and is not degenerate at
    k = 0 or k = n.
    """
    from scipy.stats import norm
    if n <= 0:
        return float("nan"), float("nan")
    if not 0 <= k <= n:
        raise ValueError(f"wilson_interval: k = {k!r}, accepted 0 <= k <= n = {n}")
    z = float(norm.ppf(0.5 + confidence / 2.0))
    p = k / n
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / den
    # exact bounds at the ends (rounding would leave 1 - 1e-16 at k = n)
    return (0.0 if k == 0 else max(0.0, mid - half)), (1.0 if k == n else min(1.0, mid + half))


def spearman(x: Sequence[float], y: Sequence[float]) -> Tuple[float, float]:
    """Spearman's rho and its p-value (NaN when fewer than 3 pairs or a constant side)."""
    from scipy.stats import spearmanr
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if x.size < 3 or np.ptp(x) == 0.0 or np.ptp(y) == 0.0:
        return float("nan"), float("nan")
    res = spearmanr(x, y)
    return float(res.statistic), float(res.pvalue)


def claim_kinds(claim: str) -> Tuple[str, ...]:
    """Battery kinds of the plants a claim's runs use: only a parameter ranged on one of
    them can drive it (a lead-acid resistance does not reach a lithium-ion comparison)."""
    from ibev_energy.paper.claims import CLAIM_SETS

    cname = claim.split("/", 1)[0]
    if cname in CLAIM_SETS:
        first, second, _p = CLAIM_SETS[cname]
        models = tuple(first) + tuple(second)
    else:  # the two further percentages compare the four IBEV models
        models = ("IMK-1", "IMK-2", "IMK-3", "IMK-4")
    return tuple(sorted({catalogue.chemistry_of(catalogue.plant_of(m)) for m in models}))


def summarise(outcomes: Sequence[Mapping[str, Mapping[str, Any]]], u: np.ndarray,
              dims: Sequence[Dimension], top: int = TOP_DRIVERS,
              confidence: float = CONFIDENCE) -> Dict[str, Dict[str, Any]]:
    """Per claim: how often it holds over the points, the interval, and its drivers.

    Parameters
    ----------
    outcomes : sequence of mapping
        Per point, :func:`claim_outcomes` (a point whose runs failed has verdict n/a).
    u : ndarray, shape (n_points, n_dims)
        The points' unit coordinates (rank correlation does not see the scaling).
    dims : sequence of Dimension

    Returns
    -------
    dict
        ``{claim: {n, n_available, holds, holds_frac, holds_ci, direction,
        direction_frac, direction_ci, verdicts, effect_pct (per point), effect_median_pct,
        effect_min_pct, effect_max_pct, spearman {dim: {rho, p}}, drivers [dim, ...]}}``.
        Points without a verdict (n/a) are left out of the fractions and counted;
        ``spearman`` holds the dimensions ranged on a battery kind the claim's runs use
        (:func:`claim_kinds`).
    """
    claims = list(outcomes[0]) if outcomes else []
    out: Dict[str, Dict[str, Any]] = {}
    for c in claims:
        verdicts = [o[c]["verdict"] for o in outcomes]
        effects = [o[c]["effect_pct"] for o in outcomes]
        avail = [i for i, v in enumerate(verdicts) if v != rv.NOT_AVAILABLE]
        n = len(avail)
        k_h = sum(verdicts[i] in HOLDS for i in avail)
        k_d = sum(verdicts[i] in DIRECTION for i in avail)
        fin = [i for i, e in enumerate(effects) if e is not None]
        ev = np.array([effects[i] for i in fin], dtype=float)
        corr = {}
        kinds = claim_kinds(c)
        for j, d in enumerate(dims):
            if not any(b[0] in kinds for b in d.bounds):
                continue  # not a parameter of any run of this claim
            rho, p = spearman(u[fin, j], ev) if fin else (float("nan"), float("nan"))
            corr[d.label] = {"rho": rho, "p": p}
        ranked = sorted((nm for nm in corr if math.isfinite(corr[nm]["rho"])),
                        key=lambda nm: -abs(corr[nm]["rho"]))
        counts: Dict[str, int] = {}
        for v in verdicts:
            counts[v] = counts.get(v, 0) + 1
        out[c] = {
            "n": len(verdicts), "n_available": n,
            "holds": k_h, "holds_frac": k_h / n if n else float("nan"),
            "holds_ci": list(wilson_interval(k_h, n, confidence)),
            "direction": k_d, "direction_frac": k_d / n if n else float("nan"),
            "direction_ci": list(wilson_interval(k_d, n, confidence)),
            "verdicts": counts, "effect_pct": effects,
            "effect_median_pct": float(np.median(ev)) if ev.size else float("nan"),
            "effect_min_pct": float(ev.min()) if ev.size else float("nan"),
            "effect_max_pct": float(ev.max()) if ev.size else float("nan"),
            "spearman": corr, "drivers": ranked[:top],
            "paper_pct": outcomes[0][c].get("paper_pct") if outcomes else None,
        }
    return out


# ------------------------------------------------------------------------------ figures
def fig_fractions(stats: Mapping[str, Mapping[str, Any]], path: str, title: str = "") -> str:
    """Fraction of vehicles per claim (holds; holds at least in direction) with intervals."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(stats)
    y = np.arange(len(names))[::-1]
    fig, ax = plt.subplots(figsize=(8.0, 0.32 * len(names) + 1.6))
    for off, key, label, mk in ((0.15, "holds", "holds (size and sign)", "o"),
                                (-0.15, "direction", "holds at least in direction", "s")):
        f = np.array([stats[c][f"{key}_frac"] for c in names], dtype=float)
        ci = np.array([stats[c][f"{key}_ci"] for c in names], dtype=float)
        err = np.clip(np.vstack([f - ci[:, 0], ci[:, 1] - f]), 0.0, None)  # rounding
        ax.errorbar(f, y + off, xerr=np.nan_to_num(err), fmt=mk, ms=4, capsize=2, label=label)
    for yi, c in zip(y, names):
        if not stats[c]["n_available"]:
            ax.text(0.5, yi, "n/a (no vehicle has a verdict)", fontsize=7, ha="center",
                    va="center", color="grey")
    ax.set_yticks(y)
    ax.set_yticklabels(names, fontsize=7)
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel(f"fraction of sampled vehicles ({CONFIDENCE:.0%} Wilson interval)")
    ax.grid(axis="x", alpha=0.3)
    # below the axes: inside, it would cover a claim's point
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=2)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _unit(claim: str) -> str:
    return "% faster SOC fall" if claim == "soc_leadacid_faster" else "% less"


def fig_drivers(stats: Mapping[str, Mapping[str, Any]], u: np.ndarray,
                dims: Sequence[Dimension], path: str, title: str = "",
                claims: Sequence[str] = DRIVER_PLOT_CLAIMS) -> str:
    """Effect size of each claim against its top driver (the driver's value on the first
    member that ranges it), the paper's figure in the corner."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    claims = [c for c in claims if c in stats]
    ncol = 3
    nrow = max(1, math.ceil(len(claims) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(11.0, 3.2 * nrow), squeeze=False)
    by_name = {d.label: (j, d) for j, d in enumerate(dims)}
    for ax, c in zip(axes.flat, claims):
        st = stats[c]
        eff = np.array([np.nan if e is None else e for e in st["effect_pct"]], dtype=float)
        if st["drivers"]:
            j, d = by_name[st["drivers"][0]]
            kind, lo, hi, _nom = d.bounds[0]
            x = lo + u[:, j] * (hi - lo)
            ax.plot(x, eff, "o", ms=4)
            rho = st["spearman"][d.label]["rho"]
            ax.set_xlabel(f"{d.name} ({kind})", fontsize=8)
            ax.set_title(f"{c}\nrho = {rho:+.2f}", fontsize=8)
        else:
            ax.plot(np.arange(eff.size), eff, "o", ms=4)
            ax.set_xlabel("vehicle (no driver: effect or parameters constant)", fontsize=8)
            ax.set_title(c, fontsize=8)
        if st.get("paper_pct") is not None:  # as text: a line at it would flatten ours
            ax.text(0.02, 0.95, f"paper: {float(st['paper_pct']):g} {_unit(c)}",
                    transform=ax.transAxes, fontsize=7, va="top")
        ax.set_ylabel(f"ours, {_unit(c)}", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(claims):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------ section
def _fmt(x: Any, sig: int = 3) -> str:
    from ibev_energy.paper.report_text import fmt
    return fmt(x, sig)


def section_ensemble(config: EnsembleConfig, dims: Sequence[Dimension], u: np.ndarray,
                     outcomes: Sequence[Mapping[str, Mapping[str, Any]]],
                     nominal: Optional[Mapping[str, Mapping[str, Any]]],
                     fig_dir: str, rel: str = "figures", extra: Optional[dict] = None) -> dict:
    """The report's ensemble section (``{"key", "title", "md", "data"}``) and its figures.

    Plain data in, so it can be tested on constructed outcomes without running anything.
    """
    from ibev_energy.paper.report_text import md_table

    extra = dict(extra or {})
    stats = summarise(outcomes, u, dims)
    title = "8. The claims across plausible vehicles (ensemble)"
    os.makedirs(fig_dir, exist_ok=True)
    figs = {}
    try:
        figs["fractions"] = fig_fractions(stats, os.path.join(fig_dir, "ensemble_fractions.png"),
                                          f"{config.n} vehicles around {config.vehicle}, "
                                          f"seed {config.seed}")
        figs["drivers"] = fig_drivers(stats, u, dims, os.path.join(fig_dir,
                                                                   "ensemble_drivers.png"),
                                      "Effect size against its top driver")
    except Exception as exc:  # a figure is not worth the section
        figs["error"] = f"{type(exc).__name__}: {exc}"
    md = [
        f"{config.n} vehicles sampled around `{config.vehicle}` ({config.method}, seed "
        f"{config.seed}) within the plausible ranges of its assumed values (the `range` and "
        f"`range_reason` of the parameter files); a vehicle, motor, gear or shaft parameter "
        f"takes the same value in both member files (one car), each pack's parameters are "
        f"their own dimensions (`[liion]`, `[leadacid]`). Each vehicle runs the Table 2 "
        f"runs of the profiles {', '.join(config.profiles)} (controller redesigned on the "
        f"vehicle, as in the report), and section 4's rules decide each claim; the "
        f"significance floor comes from "
        + ("the nominal vehicle's halved-sub-step runs" if config.floor == "nominal"
           else "each vehicle's own halved-sub-step runs")
        + f". Fractions over the vehicles with a verdict (n/a left out), "
        f"{CONFIDENCE:.0%} Wilson intervals; drivers: the sampled parameters with the largest "
        f"|Spearman rho| between the parameter and the claim's effect size (ours, % less). "
        f"With {config.n} vehicles a |rho| below about {_rho_noise(config.n)} is "
        f"indistinguishable from none (two-sided 5 %).",
        "",
        "Sampled parameters:",
        "",
    ]
    md += md_table(["parameter", "nominal", "range (per member)", "reason"],
                   [[d.label, " / ".join(f"{_fmt(b[3], 4)}" for b in d.bounds),
                     " / ".join(f"{b[0]}: [{_fmt(b[1], 4)}, {_fmt(b[2], 4)}]" for b in d.bounds),
                     d.reason] for d in dims])
    md += ["", "Claims:", ""]
    rows = []
    for c, st in stats.items():
        nom = (nominal or {}).get(c, {})
        drivers = ", ".join(f"{nm} ({st['spearman'][nm]['rho']:+.2f})" for nm in st["drivers"])
        rows.append([c, _fmt(st["paper_pct"], 4),
                     f"{_fmt(nom.get('effect_pct'))} ({nom.get('verdict', 'n/a')})" if nom
                     else "-",
                     f"{_fmt(st['effect_median_pct'])} [{_fmt(st['effect_min_pct'])}, "
                     f"{_fmt(st['effect_max_pct'])}]",
                     f"{st['holds']}/{st['n_available']}",
                     _ci(st["holds_frac"], st["holds_ci"]),
                     f"{st['direction']}/{st['n_available']}",
                     _ci(st["direction_frac"], st["direction_ci"]), drivers or "-"])
    md += md_table(["claim", "paper % less", "nominal ours % (verdict)",
                    "ours % median [min, max]", "holds", "fraction holds [95 % CI]",
                    "holds in direction", "fraction direction [95 % CI]",
                    "top drivers (Spearman rho)"], rows)
    md.append("")
    for key, p in figs.items():
        if key != "error":
            md.append(f"![ensemble {key}]({rel}/{os.path.basename(p)})")
    if "error" in figs:
        md.append(f"figures not available: {figs['error']}")
    md.append("")
    if extra.get("failed_runs"):
        md += [f"{len(extra['failed_runs'])} ensemble run(s) failed: "
               + "; ".join(extra["failed_runs"][:10]), ""]
    if extra.get("wall_s") is not None:
        md += [f"Ensemble: {extra.get('n_runs', 0)} runs, wall time {extra['wall_s']:.0f} s "
               f"({config.scheduler or f'LocalCluster of {config.jobs} worker(s)'}); run "
               f"records in `{RUNS_DIR}/` (journal, runs.csv).", ""]
    data = {
        "config": {"n": config.n, "seed": config.seed, "method": config.method,
                   "profiles": list(config.profiles), "vehicle": config.vehicle,
                   "floor": config.floor, "scheduler": config.scheduler,
                   "jobs": config.jobs, "confidence": CONFIDENCE},
        "dimensions": [{"name": d.name, "label": d.label, "reason": d.reason,
                        "bounds": [{"battery_kind": b[0], "lo": b[1], "hi": b[2],
                                    "nominal": b[3]} for b in d.bounds]} for d in dims],
        "points": [{"u": [float(x) for x in u[i]],
                    "values": {k: point_overrides(dims, u[i], k)
                               for k in sorted({b[0] for d in dims for b in d.bounds})},
                    "claims": dict(outcomes[i])} for i in range(u.shape[0])],
        "nominal_claims": dict(nominal) if nominal else None,
        "claims": stats,
        "figures": figs,
        **extra,
    }
    return {"key": "ensemble", "title": title, "md": md, "data": data}


def _ci(frac: float, ci: Sequence[float]) -> str:
    if not math.isfinite(frac):
        return "n/a"
    return f"{frac:.2f} [{ci[0]:.2f}, {ci[1]:.2f}]"


def _rho_noise(n: int) -> str:
    """|rho| that a two-sided 5 % test needs with ``n`` points (t approximation)."""
    from scipy.stats import t
    if n < 4:
        return "1 (too few vehicles)"
    tq = float(t.ppf(0.975, n - 2))
    return f"{tq / math.sqrt(n - 2 + tq * tq):.2f}"


# ------------------------------------------------------------------------------ compose
def prepare(config: EnsembleConfig) -> Tuple[Tuple[Dimension, ...], np.ndarray]:
    """The dimensions and the sample of ``config``; raises ``ValueError`` before any run."""
    dims = dimensions(family_sets(config.vehicle), config.params, config.ranges)
    return dims, sample(dims, config.n, config.seed, config.method)


def run_ensemble(config: EnsembleConfig, out_dir: str, fig_dir: str, rel: str = "figures",
                 quiet: bool = False, progress: Optional[bool] = None,
                 nominal_results: Optional[Mapping[str, Any]] = None) -> dict:
    """Sample, run and summarise; the report section (``data["failed_runs"]`` lists the
    runs that failed).

    Parameters
    ----------
    nominal_results : mapping, optional
        The report's own runs of the family's nominal vehicle, keyed ``t2/...`` and
        ``floor/...`` (:class:`runs.JobResult`): reused instead of run again.
    """
    from ibev_energy.paper.floors import numerical_floors
    from ibev_energy.offline.sweep import code_identity

    t0 = time.perf_counter()
    dims, u = prepare(config)
    have_nominal = bool(nominal_results) and all(
        k in nominal_results for k in _nominal_keys(config.profiles))
    runs = plan_runs(config, dims, u, with_nominal=not have_nominal)
    rows = execute(runs, os.path.join(out_dir, RUNS_DIR), config, quiet=quiet,
                   progress=progress)
    per_point: List[Dict[str, Any]] = [dict() for _ in range(config.n)]
    nominal: Dict[str, Any] = dict(nominal_results) if have_nominal else {}
    failed = []
    for r, row in zip(runs, rows):
        res = _job_result(r.key, row)
        if not res.ok:
            failed.append(f"{'nominal' if r.point < 0 else f'vehicle {r.point}'} {r.key}: "
                          f"{res.error}")
        (nominal if r.point < 0 else per_point[r.point])[r.key] = res
    floors_nom = numerical_floors(nominal, config.profiles)
    nominal_out = point_claims(nominal, config.profiles, floors_nom)
    outcomes = [point_claims(res, config.profiles,
                             floors_nom if config.floor == "nominal" else None)
                for res in per_point]
    from ibev_energy.offline.overrides import file_sha256
    sets = family_sets(config.vehicle)
    extra = {"failed_runs": failed, "n_runs": len(runs), "wall_s": time.perf_counter() - t0,
             "provenance": {"code": code_identity(),
                            "files": {k: {"path": p, "sha256": file_sha256(p)}
                                      for k, (p, _x) in sets.items()}},
             "nominal_from_report_runs": have_nominal}
    return section_ensemble(config, dims, u, outcomes, nominal_out, fig_dir, rel, extra)


def _nominal_keys(profiles: Sequence[str]) -> List[str]:
    return [f"{g}/{p}/{m}" for g in ("t2", "floor") for p in profiles
            for m in catalogue.SPEED_MODELS]
