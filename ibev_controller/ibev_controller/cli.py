"""``ibev-design``: LQI gain, closed-loop poles and (optionally) the estimator of one model.

Examples::

    ibev-design --model SMK-1 --source paper --json
    ibev-design --model IMK-1 --source linearized --estimator kalman --json
    ibev-design --model IMK-1 --source paper --q-diag 1 1 1 1 1 --r 0.1
    ibev-design --model IMK-1 --weights paper_raw --json

``--weights`` picks the weighting rule (``ibev_controller.lqi.WEIGHT_RULES``); the JSON
says which rule ran and, for the normalised rules, every normalising magnitude.

``--source paper`` designs on the printed matrices (``ibev_msgs_py.paper``, with the
reading fixes unless ``--as-printed``): for comparing gains with the paper only.
``--source linearized`` designs on ``ibev_plant.linearize.linearize`` (imported lazily:
the one place where the controller package composes with the plant).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Dict, List, Optional

import numpy as np

from ibev_msgs_py import catalogue
from ibev_controller.design_model import SPEED_MODELS, TORQUE_MODELS, from_printed
from ibev_controller.lqi import WEIGHT_RULES, design_lqi


def _cplx(p) -> List[List[float]]:
    return [[float(np.real(z)), float(np.imag(z))] for z in np.atleast_1d(p)]


def load_design_model(model: str, source: str, battery: Optional[str] = None,
                      params_path: Optional[str] = None, speed_kmh: float = 60.0,
                      fixed: bool = True):
    """The design model (a ``LinearModel``) of ``model`` from ``source`` (``paper`` or
    ``linearized``).

    ``battery``: the parameter set to linearize on; None picks the model's own
    (``ibev_msgs_py.catalogue.chemistry_of``), as ``ibev-sim`` and ``ibev-linearize`` do.
    """
    if source == "paper":
        return from_printed(model, fixed=fixed)
    from ibev_plant.linearize import linearize  # lazy: CLI-level composition only
    from ibev_plant.params import default_params, load_params

    if params_path:
        params = load_params(params_path)
    else:
        params = default_params(battery or catalogue.chemistry_of(model))
    return linearize(model, params, speed_kmh=speed_kmh)


def estimator_summary(kind: str, dm, dt_s: float, r_ww: float, r_vv: float,
                      noise_rule: Optional[str] = None) -> Dict[str, Any]:
    """Gain and poles of the estimator ``kind`` on the design model (JSON-friendly)."""
    from ibev_estimator import make_estimator  # the CLI composes; the cores do not

    est = make_estimator(kind, dm, dt_s, r_ww=r_ww, r_vv=r_vv, x0=dm.x_op,
                         noise_rule=noise_rule)
    out: Dict[str, Any] = {"kind": kind, "r_ww": r_ww, "r_vv": r_vv, "dt_s": dt_s,
                           "noise_rule": est.noise_rule, "r_ww_model_units": est.r_ww_model,
                           "noise_note": est.noise_note,
                           "L_discrete": [float(v) for v in est.gain]}
    for attr, key in (("L_continuous", "L_continuous"),):
        if hasattr(est, attr):
            out[key] = [float(v) for v in getattr(est, attr)]
    if hasattr(est, "poles_continuous"):
        out["poles_continuous"] = _cplx(est.poles_continuous)
    if hasattr(est, "poles_discrete"):
        out["poles_discrete"] = _cplx(est.poles_discrete)
    dropped = getattr(est, "dropped", [])
    out["zero_gain_states"] = [{"state": s, "reason": r} for s, r in dropped]
    if getattr(est, "unobservable", None):
        out["unobservable_modes"] = _cplx(est.unobservable)
    out["note"] = ("discrete filter at dt_s with Q_d (Van Loan, B_w = B) and R_d = R_vv (per-sample variance); "
                   "L_continuous is the paper's (37)-(38)")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ibev-design", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True, choices=catalogue.MODEL_NAMES)
    p.add_argument("--source", default="linearized", choices=("paper", "linearized"))
    p.add_argument("--q-diag", type=float, nargs="+", default=None,
                   help="Q_z diagonal: kept states + integrator, or all states + integrator")
    p.add_argument("--r", type=float, default=None, help="R_z (default: the rule's)")
    p.add_argument("--weights", default=None, choices=WEIGHT_RULES,
                   help="weighting rule (default: 'normalised' on --source linearized, "
                        "'paper_raw' on --source paper, 'raw' when --q-diag/--r are given)")
    p.add_argument("--rate-hz", type=float, default=100.0, help="control rate")
    p.add_argument("--battery", default=None, choices=catalogue.BATTERY_KINDS,
                   help="parameter set for --source linearized (default: the model's own, "
                        "lead-acid for IMK/IMT-2 and -4, else lithium-ion)")
    p.add_argument("--params", default=None, help="parameter YAML (overrides --battery)")
    p.add_argument("--speed-kmh", type=float, default=60.0, help="linearization speed")
    p.add_argument("--as-printed", action="store_true",
                   help="paper matrices without the reading fixes (SMK-1 b2 = 905.9)")
    p.add_argument("--estimator", default=None,
                   choices=catalogue.NODE_ESTIMATORS)
    p.add_argument("--r-ww", type=float, default=0.2, help="process-noise PSD")
    p.add_argument("--r-vv", type=float, default=0.2, help="measurement-noise variance")
    p.add_argument("--noise-rule", default=None, choices=("normalised", "paper_raw"),
                   help="how --r-ww is read (default: normalised with an operating point)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args: argparse.Namespace) -> Dict[str, Any]:
    if not (args.rate_hz > 0):
        raise ValueError(f"--rate-hz: {args.rate_hz}, accepted > 0")
    from ibev_msgs_py.contract import dt_ns_from_rate

    dt_s = dt_ns_from_rate(args.rate_hz) * 1e-9
    dm = load_design_model(args.model, args.source, args.battery, args.params,
                           args.speed_kmh, fixed=not args.as_printed)
    design = design_lqi(dm, q_diag=args.q_diag, r=args.r, dt_s=dt_s, model=args.model,
                        weights=args.weights)
    out = design.to_dict()
    out["source_notes"] = list(dm.notes)
    if args.source == "paper":
        out["warning"] = ("printed matrices: gain comparison only, not for closing the loop "
                          "on the ibev plant (input and state scaling differ)")
        try:
            from ibev_msgs_py import paper
            pg = paper.PRINTED_GAINS.get(args.model)
            if pg is not None:
                out["printed_K_z"] = list(pg["K"])
        except (ImportError, AttributeError):
            pass
    if args.estimator:
        out["estimator"] = estimator_summary(args.estimator, dm, dt_s, args.r_ww, args.r_vv,
                                             args.noise_rule)
    return out


def _text(out: Dict[str, Any]) -> str:
    lines = [f"{out['model']} ({out['mode']} mode, source {out['source']}), dt_s = {out['dt_s']}"]
    w = out.get("weights", {})
    lines.append(f"weights rule: {w.get('rule')}"
                 + (f" (scales: {'; '.join(w['scales'])})" if w.get("scales") else ""))
    lines.append("K_z (continuous, (31)) = [" + " ".join(f"{v:.4g}" for v in out["K_z"])
                 + "]  over " + ", ".join(out["kept_states"]) + ", x_i")
    lines.append(f"K_z of the law that runs ({out['law']}, dt_s = {out['dt_s']}) = ["
                 + " ".join(f"{v:.4g}" for v in out["K_zd"]) + "]")
    if "printed_K_z" in out:
        lines.append("printed K_z = " + str(out["printed_K_z"]))
    for e in out["excluded"]:
        lines.append(f"excluded {e['state']}: {e['reason']}")
    lines.append("closed-loop poles: " + ", ".join(
        f"{re:.4g}{im:+.4g}j" if im else f"{re:.4g}" for re, im in out["poles_continuous"]))
    lines.append(f"sampled loop max |z| = {out['max_abs_pole_discrete']:.6f}")
    if "estimator" in out:
        est = out["estimator"]
        if "L_continuous" in est:
            lines.append("L (continuous) = [" + " ".join(f"{v:.4g}" for v in est["L_continuous"]) + "]")
        lines.append("L (discrete) = [" + " ".join(f"{v:.4g}" for v in est["L_discrete"]) + "]")
        lines.append(f"noise rule {est['noise_rule']}: {est['noise_note']}")
    for n in out["notes"]:
        lines.append("note: " + n)
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        out = run(args)
    except ValueError as exc:
        print(f"ibev-design: error: {exc}", file=sys.stderr)
        return 2
    except (TypeError, OSError) as exc:  # a vehicle file of the wrong shape, unreadable
        print(f"ibev-design: error: --params {args.params}: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - yaml.YAMLError: name the file and the line
        if type(exc).__module__.split(".")[0] != "yaml":
            raise
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        print(f"ibev-design: error: --params {args.params}: malformed YAML at {where}: "
              f"{problem}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2) if args.json else _text(out))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
