"""Verdict logic of the paper-reproduction report: print precision and the three verdicts.

Every printed number of the paper gets exactly one of three verdicts:

``reproduced``
    our number agrees with the printed one *within print precision*:
    ``|ours - printed| <= half a unit of the last printed digit`` (:func:`print_unit`),
    or within an explicitly stated relative tolerance where the print is a rounded figure.
``not reproduced``
    we computed a number and it is outside that tolerance; the report shows both.
``not reproducible as stated``
    a structural identity rules the printed value out, whatever the parameters
    (e.g. ``|integrator gain| = sqrt(q_i / r)`` of a single-input LQI, or an ARE that has
    no stabilizing solution); the reason is given.

A fourth, non-verdict state, ``not available``, marks a number we could not compute in
this run (a core is missing or a run failed); the reason is given and no number is shown.

Pure functions, numpy only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from decimal import Decimal
from typing import List, Optional, Sequence

import numpy as np

REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
NOT_REPRODUCIBLE = "not reproducible as stated"
NOT_AVAILABLE = "not available"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, NOT_REPRODUCIBLE, NOT_AVAILABLE)


def print_unit(printed: float) -> float:
    """One unit of the last significant printed digit of a number stored as a float.

    The paper's numbers are stored as Python floats; their shortest ``repr`` is the printed
    digit string (``0.008`` -> unit 0.001, ``-8.58e-05`` -> 1e-07, ``294.1`` -> 0.1).
    Trailing zeros of an integer part are taken as not significant (``20200.0``, printed
    ``2.02x10^4``, -> unit 100); where the print is known to be finer, pass the unit
    explicitly to :func:`compare_value`.

    Parameters
    ----------
    printed : float
        The printed value (finite, non-zero; zero has no last digit, see
        :func:`zero_unit`).

    Returns
    -------
    float
        The unit (> 0).
    """
    value = float(printed)
    if not np.isfinite(value) or value == 0.0:
        raise ValueError(f"printed must be finite and non-zero, got {printed!r}")
    exponent = Decimal(repr(value)).normalize().as_tuple().exponent
    return float(10.0 ** int(exponent))


def zero_unit(printed_values: Sequence[float]) -> float:
    """Unit for a printed 0 inside a block: the finest printed digit of the same block.

    A printed 0 in a matrix says "below what this block prints"; we take the finest
    digit place that any non-zero entry of the same block uses. A block of zeros only
    gets unit 1e-12 (a structural zero).
    """
    units = [print_unit(v) for v in np.asarray(printed_values, dtype=float).ravel()
             if v != 0.0 and np.isfinite(v)]
    return min(units) if units else 1e-12


@dataclass(frozen=True)
class Comparison:
    """One printed number against ours.

    Attributes
    ----------
    printed : float
        The paper's value.
    ours : float or None
        Our value; None when not available.
    tolerance : float
        Absolute tolerance used (half a print unit, or rel_tol * |printed|).
    verdict : str
        One of :data:`VERDICTS`.
    reason : str
        Why (tolerance rule, or why not reproducible / not available).
    """

    printed: float
    ours: Optional[float]
    tolerance: float
    verdict: str
    reason: str

    @property
    def ratio(self) -> Optional[float]:
        """ours / printed (None if either is missing or printed is 0)."""
        if self.ours is None or self.printed == 0.0:
            return None
        return float(self.ours) / float(self.printed)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ratio"] = self.ratio
        return d


def compare_value(ours: Optional[float], printed: float, *, unit: Optional[float] = None,
                  rel_tol: Optional[float] = None, zero_tol_unit: Optional[float] = None,
                  unavailable_reason: str = "") -> Comparison:
    """Compare one of our numbers with a printed one.

    Parameters
    ----------
    ours : float or None
        Our value; None gives verdict ``not available`` (``unavailable_reason`` says why).
    printed : float
        The printed value.
    unit : float, optional
        Print unit to use instead of :func:`print_unit` (e.g. 1 Wh for ``1.674x10^3``).
    rel_tol : float, optional
        A stated relative tolerance for a rounded print; used instead of the unit rule.
    zero_tol_unit : float, optional
        Print unit for a printed 0 (see :func:`zero_unit`); default 1e-12.

    Returns
    -------
    Comparison
    """
    printed = float(printed)
    if rel_tol is not None:
        if not (rel_tol > 0.0):
            raise ValueError(f"rel_tol must be > 0, got {rel_tol!r}")
        tol = rel_tol * abs(printed)
        rule = f"|ours - printed| <= {rel_tol:g} x |printed| (stated relative tolerance)"
    else:
        if printed == 0.0:
            u = zero_tol_unit if zero_tol_unit is not None else 1e-12
            rule_u = "finest digit printed in the same block"
        elif unit is not None:
            u = float(unit)
            rule_u = "print unit"
        else:
            u = print_unit(printed)
            rule_u = "last printed digit"
        if not (u > 0.0):
            raise ValueError(f"unit must be > 0, got {u!r}")
        tol = 0.5 * u
        rule = f"|ours - printed| <= {tol:.3g} (half a unit of the {rule_u})"
    if ours is None or not np.isfinite(ours):
        why = unavailable_reason or "our value is not available"
        if ours is not None:
            why = f"our value is {ours!r}; {why}".rstrip("; ")
        return Comparison(printed, None, tol, NOT_AVAILABLE, why)
    ours_f = float(ours)
    diff = abs(ours_f - printed)
    if diff <= tol * (1.0 + 1e-12):
        return Comparison(printed, ours_f, tol, REPRODUCED, rule)
    return Comparison(printed, ours_f, tol, NOT_REPRODUCED,
                      f"|ours - printed| = {diff:.3g} > {tol:.3g}; rule: {rule}")


@dataclass(frozen=True)
class BlockVerdict:
    """Verdict of a whole printed block (matrix, gain vector) from its entry comparisons."""

    verdict: str
    reason: str
    n_entries: int
    n_reproduced: int
    entries: List[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return asdict(self)


def compare_block(ours, printed, *, labels: Optional[Sequence[str]] = None,
                  unavailable_reason: str = "", structural: Optional[str] = None,
                  rel_tol: Optional[float] = None) -> BlockVerdict:
    """Entry-wise comparison of a printed array with ours (same shape).

    The block is ``reproduced`` only if every entry is. ``structural`` (a reason string)
    forces ``not reproducible as stated`` for the block while the entries are still
    compared and shown.

    Parameters
    ----------
    ours : array_like or None
        Our block; None -> every entry ``not available``.
    printed : array_like
        The printed block (any shape).
    labels : sequence of str, optional
        One label per entry in C order (default ``"(i, j)"`` indices).
    """
    p = np.asarray(printed, dtype=float)
    zu = zero_unit(p)
    if ours is not None:
        o = np.asarray(ours, dtype=float)
        if o.shape != p.shape:
            ours = None
            unavailable_reason = (f"shape of ours {o.shape} differs from printed {p.shape}; "
                                  + unavailable_reason).rstrip("; ")
    idx = list(np.ndindex(p.shape)) if p.ndim else [()]
    if labels is None:
        labels = [str(tuple(int(i) for i in ix)) if len(ix) > 1 else str(ix[0] if ix else 0)
                  for ix in idx]
    entries = []
    n_rep = 0
    worst = None
    for lab, ix in zip(labels, idx):
        ov = None if ours is None else float(np.asarray(ours, dtype=float)[ix])
        c = compare_value(ov, float(p[ix]), zero_tol_unit=zu, rel_tol=rel_tol,
                          unavailable_reason=unavailable_reason)
        d = c.as_dict()
        d["entry"] = lab
        entries.append(d)
        if c.verdict == REPRODUCED:
            n_rep += 1
        elif c.verdict == NOT_REPRODUCED:
            excess = abs(c.ours - c.printed) / max(c.tolerance, 1e-300)
            if worst is None or excess > worst[0]:
                worst = (excess, lab, c)
    n = len(entries)
    if ours is None:
        verdict, reason = NOT_AVAILABLE, unavailable_reason or "our block is not available"
    elif n_rep == n:
        verdict, reason = REPRODUCED, f"all {n} entries within print precision"
    else:
        verdict = NOT_REPRODUCED
        w = worst[2]
        reason = (f"{n - n_rep} of {n} entries outside print precision; worst {worst[1]}: "
                  f"printed {w.printed:.4g}, ours {w.ours:.4g}")
    if structural:
        verdict, reason = NOT_REPRODUCIBLE, structural + ("; " + reason if reason else "")
    return BlockVerdict(verdict, reason, n, n_rep, entries)


def integrator_identity(k_integrator_printed: float, q_i: float, r: float) -> dict:
    """The structural identity of a single-input LQI: ``|K_i| = sqrt(q_i / r)``.

    From the return-difference (Kalman) equality at s -> 0 with Q diagonal and a plant
    whose DC gain is finite and non-zero, the integrator gain magnitude is fixed by the
    weights alone, independent of the plant matrices. A printed K_i that violates it
    (outside print precision) cannot come from the stated weights.

    Returns
    -------
    dict
        ``expected`` (sqrt(q_i/r)), ``printed``, ``holds`` (bool), ``tolerance``, ``reason``.
    """
    if not (q_i >= 0.0 and r > 0.0):
        raise ValueError(f"need q_i >= 0 and r > 0, got q_i={q_i!r}, r={r!r}")
    expected = float(np.sqrt(q_i / r))
    c = compare_value(abs(float(k_integrator_printed)), abs(float(k_integrator_printed)))
    tol = c.tolerance
    holds = abs(abs(float(k_integrator_printed)) - expected) <= tol * (1.0 + 1e-12)
    reason = (f"|K_i| must equal sqrt(q_i/r) = sqrt({q_i:g}/{r:g}) = {expected:.4g}; "
              f"printed {k_integrator_printed:g} "
              + ("agrees within print precision" if holds else
                 f"differs by {abs(abs(k_integrator_printed) - expected):.3g} > {tol:.3g}"))
    return {"expected": expected, "printed": float(k_integrator_printed), "holds": bool(holds),
            "tolerance": tol, "reason": reason}


def find_identity_slot(k_printed: Sequence[float], expected: float) -> Optional[int]:
    """Index of a printed gain entry whose magnitude matches ``expected`` within print precision."""
    for i, k in enumerate(k_printed):
        if k != 0.0 and abs(abs(k) - expected) <= 0.5 * print_unit(k) * (1.0 + 1e-12):
            return i
    return None


def percent_reduction(value: float, reference: float) -> float:
    """``100 * (1 - value / reference)``: how much less ``value`` uses than ``reference`` (%)."""
    if reference == 0.0 or not np.isfinite(reference):
        return float("nan")
    return 100.0 * (1.0 - float(value) / float(reference))


def claim_verdict(ours_pct: float, paper_pct: float, *, rel_band: float = 0.25) -> dict:
    """Does a printed "X uses about p% less than Y" survive with our numbers?

    Rule (stated in the report): the *direction* holds when ours > 0; the *magnitude*
    holds when ``|ours - paper| <= rel_band * |paper|`` (default 25 % of the paper's
    figure, i.e. "about p %").
    """
    if not np.isfinite(ours_pct):
        return {"verdict": NOT_AVAILABLE, "direction_holds": None, "magnitude_holds": None,
                "reason": "our percentage is not available"}
    direction = ours_pct > 0.0
    magnitude = abs(ours_pct - paper_pct) <= rel_band * abs(paper_pct)
    if direction and magnitude:
        verdict, reason = "holds", (f"ours {ours_pct:.2f} % vs paper {paper_pct:.2f} %: "
                                    f"within {rel_band:.0%} of the paper's figure")
    elif direction:
        verdict, reason = "holds in direction only", (
            f"ours {ours_pct:.2f} % vs paper {paper_pct:.2f} %: same sign, magnitude off by "
            f"{ours_pct - paper_pct:+.2f} points (band {rel_band:.0%} of the paper's figure)")
    else:
        verdict, reason = "does not hold", (
            f"ours {ours_pct:.2f} %: the first set uses {'more' if ours_pct < 0 else 'as much'}"
            f" energy, paper says {paper_pct:.2f} % less")
    return {"verdict": verdict, "direction_holds": bool(direction),
            "magnitude_holds": bool(magnitude), "reason": reason}


# --------------------------------------------------------------------------- significance
#: A difference between two of our numbers counts only when it is at least this share of
#: the larger of the two (1 %) ...
SIGNIFICANCE_REL = 0.01
#: ... and at least this many times the numerical floor (the change of the same number
#: when the plant's integration sub-step is halved).
SIGNIFICANCE_FACTOR = 10.0
NO_MEASURABLE_DIFFERENCE = "no measurable difference"


def significance_floor(scale: float, numerical_floor: float) -> float:
    """Smallest difference between two numbers of size ``scale`` that counts.

    ``max(SIGNIFICANCE_REL * |scale|, SIGNIFICANCE_FACTOR * numerical_floor)``; a missing
    (NaN) numerical floor makes the floor NaN: nothing can be called significant then.
    """
    nf = float(numerical_floor)
    if not np.isfinite(nf) or nf < 0.0:
        return float("nan")
    return max(SIGNIFICANCE_REL * abs(float(scale)), SIGNIFICANCE_FACTOR * nf)


def difference(a: float, b: float, numerical_floor: float) -> dict:
    """Is ``a - b`` a measurable difference? (:func:`significance_floor` of max(|a|, |b|)).

    Returns ``{"diff", "floor", "significant", "reason"}``; ``significant`` is None when a
    value or the floor is missing.
    """
    a, b = float(a), float(b)
    if not (np.isfinite(a) and np.isfinite(b)):
        return {"diff": float("nan"), "floor": float("nan"), "significant": None,
                "reason": "a value is not available"}
    floor = significance_floor(max(abs(a), abs(b)), numerical_floor)
    d = a - b
    if not np.isfinite(floor):
        return {"diff": d, "floor": floor, "significant": None,
                "reason": "the numerical floor is not available"}
    sig = abs(d) >= floor
    return {"diff": d, "floor": floor, "significant": bool(sig),
            "reason": (f"|difference| {abs(d):.4g} {'>=' if sig else '<'} floor {floor:.4g} "
                       f"(max of {SIGNIFICANCE_REL:.0%} and {SIGNIFICANCE_FACTOR:g} x the "
                       f"numerical floor {float(numerical_floor):.3g})")}


def floor_pct(numerical_floor_rel: float) -> float:
    """The significance floor of a percentage difference, in percentage points, from the
    relative numerical floor of the numbers it is made of."""
    nf = float(numerical_floor_rel)
    if not np.isfinite(nf):
        return float("nan")
    return 100.0 * max(SIGNIFICANCE_REL, SIGNIFICANCE_FACTOR * nf)


def claim_verdict_measured(ours_pct: float, paper_pct: float, floor_points: float, *,
                           rel_band: float = 0.25) -> dict:
    """:func:`claim_verdict` behind the significance floor.

    A claim "X uses p % less than Y" *holds* (in size or in direction) only when our
    percentage exceeds ``floor_points`` (:func:`floor_pct`); below it the verdict is
    :data:`NO_MEASURABLE_DIFFERENCE`, whatever its sign.
    """
    if not np.isfinite(ours_pct):
        return claim_verdict(ours_pct, paper_pct, rel_band=rel_band)
    if not np.isfinite(floor_points):
        return {"verdict": NOT_AVAILABLE, "direction_holds": None, "magnitude_holds": None,
                "floor_pct": floor_points,
                "reason": f"ours {ours_pct:.3g} %, but the numerical floor is not available"}
    if abs(ours_pct) < floor_points:
        return {"verdict": NO_MEASURABLE_DIFFERENCE, "direction_holds": None,
                "magnitude_holds": None, "floor_pct": floor_points,
                "reason": (f"ours {ours_pct:.3g} % is below the significance floor "
                           f"{floor_points:.3g} points; paper says {paper_pct:.3g} %")}
    out = claim_verdict(ours_pct, paper_pct, rel_band=rel_band)
    out["floor_pct"] = floor_points
    return out


# --------------------------------------------------------------------------- matrix entries
PRINTED_ZERO = "printed zero"
STRUCTURAL = "structural"
CIRCULAR = "circular"
INDEPENDENT = "independent"
#: The four classes of a printed matrix entry; only the last can test the model.
ENTRY_CLASSES = (PRINTED_ZERO, STRUCTURAL, CIRCULAR, INDEPENDENT)


def entry_class(printed: float, *, structural: bool, circular: bool) -> str:
    """Class of one printed matrix entry.

    ``printed zero`` (a 0 says only "below the print"), ``structural`` (an output row or a
    kinematic identity such as theta-dot = omega: true of any parameter set), ``circular``
    (the entry, or a product it is part of, was used to derive or fit a parameter of the
    vehicle: agreement cannot fail) and ``independent`` (everything else: the entries that
    can test the model). Checked in that order.
    """
    if float(printed) == 0.0:
        return PRINTED_ZERO
    if structural:
        return STRUCTURAL
    if circular:
        return CIRCULAR
    return INDEPENDENT


# --------------------------------------------------------------------------- transients
def transient_verdict(ours_s: Optional[float], printed_s: float, *, horizon_s: float,
                      unit: float = 1.0, ran: bool = True, what: str = "settles") -> Comparison:
    """A printed "about T s" against ours, with "never within the run" a failure.

    ``ours_s`` None with ``ran`` True means the quantity never settled within the run's
    ``horizon_s``: that is *not reproduced* (the printed time is a claim that it does), not
    "not available". Only a run that did not happen is not available. Tolerance: half a
    unit of the printed digit (``unit``: "about 4 s" read to 1 s).
    """
    if not ran:
        return compare_value(None, printed_s, unit=unit, unavailable_reason="run failed")
    if ours_s is None:
        return Comparison(float(printed_s), None, 0.5 * unit, NOT_REPRODUCED,
                          f"never {what} within the {horizon_s:g} s of the run; paper "
                          f"{printed_s:g} s")
    return compare_value(ours_s, printed_s, unit=unit)


def never_settles_verdict(ours_s: Optional[float], *, horizon_s: float,
                          ran: bool = True) -> dict:
    """The printed "does not reach steady state": reproduced only when ours never settles."""
    if not ran:
        return {"verdict": NOT_AVAILABLE, "ours": None, "reason": "run failed"}
    if ours_s is None:
        return {"verdict": REPRODUCED, "ours": None,
                "reason": f"never settles within the {horizon_s:g} s of the run"}
    return {"verdict": NOT_REPRODUCED, "ours": float(ours_s),
            "reason": f"settles at {ours_s:.3g} s; the paper says it does not"}


# --------------------------------------------------------------------------- scale-free
def ranking_verdict(ours: dict, printed: dict, floors: Optional[dict] = None) -> dict:
    """Does our ranking of the same items match the printed one? (Kendall tau-b.)

    Parameters
    ----------
    ours, printed : dict
        item -> value (the same items; missing or non-finite ours -> not available).
    floors : dict, optional
        item -> numerical floor of our value (:func:`difference`); a pair whose difference
        is below its significance floor is a *tie* in ours.

    Rule: reproduced when every pair is ordered as printed with a measurable difference;
    otherwise not reproduced, listing the pairs in the other order and the tied pairs.
    """
    items = list(printed)
    if any(ours.get(k) is None or not np.isfinite(ours[k]) for k in items):
        return {"verdict": NOT_AVAILABLE, "tau": None, "discordant": [], "ties": [],
                "reason": "a value of ours is not available"}
    conc = disc = ties_o = ties_p = 0
    disc_pairs, tie_pairs = [], []
    for i, a in enumerate(items):
        for b in items[i + 1:]:
            sp = np.sign(printed[a] - printed[b])
            nf = max((floors or {}).get(a, 0.0), (floors or {}).get(b, 0.0))
            d = difference(ours[a], ours[b], nf)
            so = np.sign(d["diff"]) if d["significant"] else 0.0
            if sp == 0:
                ties_p += 1
            if so == 0:
                ties_o += 1
                tie_pairs.append([a, b])
            elif sp != 0 and so == sp:
                conc += 1
            elif sp != 0:
                disc += 1
                disc_pairs.append([a, b])
    n0 = len(items) * (len(items) - 1) // 2
    denom = np.sqrt(float(n0 - ties_p) * float(n0 - ties_o))
    tau = float((conc - disc) / denom) if denom > 0 else float("nan")
    ok = disc == 0 and ties_o == 0 and conc == n0
    reason = (f"Kendall tau-b {tau:.3f} over {n0} pairs: {conc} as printed, {disc} in the "
              f"other order, {ties_o} without a measurable difference in ours")
    return {"verdict": REPRODUCED if ok else NOT_REPRODUCED, "tau": tau,
            "discordant": disc_pairs, "ties": tie_pairs, "reason": reason}


def ratio_verdict(ours_num: float, ours_den: float, printed_num: float, printed_den: float,
                  *, print_unit_abs: float, numerical_floor_rel: float = 0.0) -> dict:
    """Is a printed ratio between two models (same index, same profile) reproduced?

    Tolerance on the ratio, relative: the print precision of the two printed values
    (``print_unit_abs / 2`` each, propagated) or the significance floor
    (:data:`SIGNIFICANCE_REL`, ``SIGNIFICANCE_FACTOR`` x the relative numerical floor of
    ours), whichever is larger.
    """
    pr = float(printed_num) / float(printed_den)
    if not all(np.isfinite(v) for v in (ours_num, ours_den)) or ours_den == 0.0:
        return {"verdict": NOT_AVAILABLE, "printed": pr, "ours": None, "tolerance_rel": None,
                "reason": "a value of ours is not available"}
    our = float(ours_num) / float(ours_den)
    prec = 0.5 * print_unit_abs * (1.0 / abs(printed_num) + 1.0 / abs(printed_den))
    tol = max(prec, SIGNIFICANCE_REL, SIGNIFICANCE_FACTOR * float(numerical_floor_rel))
    dev = abs(our / pr - 1.0) if pr != 0 else float("inf")
    ok = dev <= tol * (1.0 + 1e-12)
    return {"verdict": REPRODUCED if ok else NOT_REPRODUCED, "printed": pr, "ours": our,
            "tolerance_rel": tol,
            "reason": f"ours/printed - 1 = {our / pr - 1.0:+.3g} ({'within' if ok else 'outside'}"
                      f" {tol:.3g})"}


# --------------------------------------------------------------------------- lower bound
def lower_bound_verdict(value: float, bound: float, *, rel_slack: float = 1e-9) -> dict:
    """A run's energy against a lower bound that every run of its kind must respect.

    ``holds`` when ``value >= bound`` (to ``rel_slack`` of rounding); a run below it means
    the bound (or the run's energy bookkeeping) is wrong, and is reported as such.
    """
    if not (np.isfinite(value) and np.isfinite(bound)):
        return {"holds": None, "margin": float("nan"), "reason": "a value is not available"}
    ok = float(value) >= float(bound) - rel_slack * max(abs(bound), 1e-300)
    return {"holds": bool(ok), "margin": float(value) - float(bound),
            "reason": (f"run {value:.6g} {'>=' if ok else '<'} bound {bound:.6g}"
                       + ("" if ok else ": the bound is violated, so it is not a lower bound "
                          "(or the run's bookkeeping is wrong)"))}
