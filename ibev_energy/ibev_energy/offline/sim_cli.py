"""``ibev-sim``: one offline closed-loop run (or a sweep of them) and its energy report.

Examples::

    ibev-sim --model IMK-1 --cycle flat --json
    ibev-sim --design-model SMK-1 --plant IMK-1 --cycle wltc3b --noise --seed 3 --trace run.csv
    ibev-sim --model IMK-1 --cycle nedc --vehicle my_car.yaml --design nominal
    ibev-sim --sweep --models IMK-1,IMK-3 --cycles nedc,wltc3b --estimators kalman,none \\
             --seeds 0-3 --noise --out sweep_out --jobs 2
    ibev-sim --sweep --spec mass.yaml --out sweep_out --scheduler tcp://10.0.0.5:8786

``--model M`` is the design model M on the plant the paper tests it on (SMK-1 -> IMK-1,
SMK-2 -> IMK-3, IMK-k -> IMK-k, torque twins alike); ``--design-model`` and ``--plant``
choose either side independently. ``--engine reference`` runs the plain Python loop over
the core objects instead of the fused compiled loop (same report, slower). ``--vehicle FILE``
runs the plant on that vehicle parameter file, and the design on it too unless
``--design nominal``; ``--vehicle NAME`` names a shipped vehicle (``ibev-sim
--list-vehicles``): a family (``molina_itb3``, the default car of every run; ``paper_fit``, the
set fitted to the paper's printed matrices) runs its member of the plant's chemistry, a member
(``paper_fit_leadacid``) runs as named.

A sweep runs on Dask (``ibev_energy.offline.sweep``): a local cluster of ``--jobs`` processes, or the
cluster of ``--scheduler``; ``--spec`` reads its runs from a sweep spec file
(``ibev_energy.offline.sweep_spec``). Started again with the same ``--out`` it runs only what is not
in that directory's journal yet.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import List, Optional, Sequence

from ibev_msgs_py import catalogue
from ibev_plant.params import vehicle_path

from ibev_energy.offline.runner import (CONTROLLERS, DESIGNS, ENGINES, ESTIMATORS, MODELS, Scenario,
                                        run_scenario, vehicle_params)


def _list(text: str, accepted: Optional[Sequence[str]], what: str) -> List[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"{what}: empty list {text!r}")
    if accepted is not None:
        bad = [t for t in items if t not in accepted]
        if bad:
            raise argparse.ArgumentTypeError(
                f"{what}: {', '.join(repr(b) for b in bad)} not accepted; accepted: "
                f"{', '.join(accepted)}")
    return items


def _seeds(text: str) -> List[int]:
    """``0,1,5`` or ``0-4`` (inclusive) or a mix ``0-2,7``."""
    out: List[int] = []
    for part in _list(text, None, "--seeds"):
        try:
            if "-" in part:
                lo, hi = (int(p) for p in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"--seeds: {part!r} not accepted; accepted integers >= 0 as 'N', 'A-B' "
                f"or a comma list") from None
    if any(s < 0 for s in out):
        raise argparse.ArgumentTypeError(f"--seeds: {text!r} has a negative seed; accepted >= 0")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ibev-sim", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=MODELS, default=None, metavar="M",
                   help=f"design model on its default plant; one of {', '.join(MODELS)}")
    p.add_argument("--cycle", default=None,
                   help="cycle name (flat, nedc, wltc3b, ... see ibev-cycles) or a CSV path")
    p.add_argument("--design-model", choices=MODELS, default=None, metavar="M",
                   help="design model (alternative spelling of --model; give one)")
    p.add_argument("--plant", choices=MODELS, default=None, metavar="M",
                   help="nonlinear plant model (default: the paper's pairing)")
    p.add_argument("--estimator", choices=ESTIMATORS, default=catalogue.DEFAULT_ESTIMATOR,
                   help=f"default {catalogue.DEFAULT_ESTIMATOR} (the paper's: "
                        f"{catalogue.PAPER_ESTIMATOR})")
    p.add_argument("--controller", choices=CONTROLLERS, default=catalogue.DEFAULT_CONTROLLER,
                   help=f"default {catalogue.DEFAULT_CONTROLLER} (the paper's: "
                        f"{catalogue.PAPER_CONTROLLER}; docs/control_laws.md)")
    p.add_argument("--noise", action="store_true", help="measurement noise on y (R_vv = 0.2)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--rate-hz", type=float, default=100.0, help="control rate (default 100)")
    p.add_argument("--vehicle", default=None, metavar="NAME|FILE.yaml",
                   help="vehicle of the plant: a name (see --list-vehicles; a family runs its "
                        "member of the plant's chemistry) or a parameter file (default: "
                        "molina_itb3)")
    p.add_argument("--list-vehicles", action="store_true",
                   help="list the vehicle names (families and members) and exit")
    p.add_argument("--design", choices=DESIGNS, default="redesign",
                   help="redesign: controller designed on the run's vehicle (default); "
                        "nominal: on the design model's default set")
    p.add_argument("--lqi-q-int", type=float, default=None, metavar="W",
                   help="LQI integrator weight in Q_z, > 0 (default: the design rule's, 1 "
                        "on normalised coordinates)")
    p.add_argument("--lqi-r", type=float, default=None, metavar="W",
                   help="LQI R_z, > 0 (default: the design rule's, 1 on normalised "
                        "coordinates; larger: a gentler duty)")
    p.add_argument("--engine", choices=ENGINES, default="fast",
                   help="fast: fused compiled loop (default); reference: Python loop")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--trace", default=None, metavar="FILE.csv", help="per-step trace CSV")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    g = p.add_argument_group("sweep")
    g.add_argument("--sweep", action="store_true", help="run a grid instead of one run")
    g.add_argument("--models", type=lambda t: _list(t, MODELS, "--models"), default=None,
                   help="comma list of design models")
    g.add_argument("--cycles", type=lambda t: _list(t, None, "--cycles"), default=None,
                   help="comma list of cycles")
    g.add_argument("--estimators", type=lambda t: _list(t, ESTIMATORS, "--estimators"),
                   default=None, help="comma list of estimators")
    g.add_argument("--seeds", type=_seeds, default=None, help="e.g. 0-4 or 0,3,7")
    g.add_argument("--spec", default=None, metavar="FILE.yaml",
                   help="sweep spec file (axes, vehicle parameters, samples); instead of "
                        "the axis options")
    g.add_argument("--out", default="ibev_sweep",
                   help="output directory (journal.jsonl, runs.jsonl, runs.csv, "
                        "runs.parquet/); an existing one is resumed")
    g.add_argument("--jobs", type=int, default=None,
                   help="worker processes of the local cluster (default: the usable cores)")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this Dask scheduler's workers instead of a local cluster")
    g.add_argument("--batch-s", type=float, default=None, metavar="S",
                   help="estimated seconds of runs per Dask task (default 1; 0: one run "
                        "per task)")
    g.add_argument("--no-plots", action="store_true",
                   help="do not draw OUT/plots/<parameter>.png at the end (energy and drive "
                        "quality against each swept parameter; ibev-sweep-plots OUT draws "
                        "them later)")
    return p


#: Options a spec file replaces (its axes and base say the same).
_SPEC_REPLACES = ("model", "design_model", "plant", "cycle", "estimator", "controller",
                  "noise", "seed", "rate_hz", "vehicle", "design", "lqi_q_int", "lqi_r",
                  "models", "cycles", "estimators", "seeds")


def _flat_items(report: dict, prefix: str = ""):
    """(name, value) pairs with nested blocks as ``block.key`` (lists as their length)."""
    for k, v in report.items():
        if isinstance(v, dict):
            yield from _flat_items(v, f"{prefix}{k}.")
        elif isinstance(v, list):
            yield f"{prefix}{k}", f"[{len(v)} entries]"
        else:
            yield f"{prefix}{k}", v


def _human(report: dict) -> str:
    items = list(_flat_items(report))
    width = max(len(k) for k, _ in items)
    lines = []
    for k, v in items:
        if isinstance(v, float):
            v = f"{v:.6g}"
        lines.append(f"{k:<{width}}  {v}")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    from ibev_energy.offline.trace import Progress

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_vehicles:
        sys.stdout.write(list_vehicles(args.json) + "\n")
        return 0
    try:
        if args.sweep:
            return _sweep(parser, args)
        for opt in ("spec", "scheduler", "jobs", "batch_s"):
            if getattr(args, opt) is not None:
                parser.error(f"--{opt.replace('_', '-')}: accepted with --sweep only")
        if args.no_plots:
            parser.error("--no-plots: accepted with --sweep only")
        if args.cycle is None:
            parser.error("--cycle: required (e.g. flat, nedc, wltc3b or a CSV path)")
        design = args.design_model or args.model
        if design is None:
            parser.error("--model or --design-model: required; accepted: " + ", ".join(MODELS))
        if args.model and args.design_model and args.model != args.design_model:
            parser.error(f"--model {args.model} and --design-model {args.design_model} disagree; "
                         f"give one of them")
        plant = args.plant or catalogue.plant_of(design)
        vehicle = None if args.vehicle is None else str(vehicle_path(args.vehicle, plant))
        sc = Scenario(model=design, cycle=args.cycle, plant=args.plant,
                      estimator=args.estimator, controller=args.controller, noise=args.noise,
                      seed=args.seed, rate_hz=args.rate_hz, vehicle=vehicle,
                      design=args.design, lqi_q_int=args.lqi_q_int, lqi_r=args.lqi_r)
        if sc.vehicle is not None:
            vehicle_params(sc)  # a bad vehicle file is named before anything is built
        progress = None if args.quiet else Progress(label=sc.label())
        res = run_scenario(sc, trace_path=args.trace, progress=progress, engine=args.engine,
                           setup_cache=True)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        sys.stderr.write(f"ibev-sim: error: {exc}\n")
        return 2
    if args.json:
        sys.stdout.write(dumps_report(res.report) + "\n")
    else:
        sys.stdout.write(_human(res.report) + "\n")
    return 0


def list_vehicles(as_json: bool = False) -> str:
    """The accepted ``--vehicle`` names (``ibev_plant.params.vehicle_listing``)."""
    from ibev_plant.params import vehicle_listing

    rows = vehicle_listing()
    if as_json:
        from ibev_msgs_py import jsonio
        return jsonio.dumps(list(rows), indent=None)
    out = [f"{'name':<22} {'kind':<7} {'m_v_kg':>8} {'rpm/(km/h)':>10}  members / file"]
    for r in rows:
        what = (", ".join(r["members"]) + (" (default)" if r["default"] else "")
                if r["kind"] == "family" else f"{r['battery_kind']}: {r['file']}")
        out.append(f"{r['name']:<22} {r['kind']:<7} {r['m_v_kg']:>8.6g} "
                   f"{r['rpm_per_kmh']:>10.4g}  {what}")
    return "\n".join(out)


def dumps_report(report: dict) -> str:
    """One report as a single strict-JSON line (NaN as null, key order kept)."""
    from ibev_msgs_py import jsonio
    return jsonio.dumps(report, indent=None)


def _sweep(parser: argparse.ArgumentParser, args) -> int:
    """``--sweep``: build the runs (spec file or axis options), check them, run them."""
    from ibev_energy.offline import sweep
    from ibev_energy.offline.sweep_spec import SpecError, cli_sweep, load_spec

    if args.trace:
        parser.error("--trace: not accepted with --sweep (one trace per run is too much)")
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs: {args.jobs}, accepted an integer >= 1")
    if args.jobs is not None and args.scheduler:
        parser.error("--jobs: not accepted with --scheduler (the cluster has its own workers)")
    if args.batch_s is not None and not (args.batch_s >= 0.0 and args.batch_s < 1e6):
        parser.error(f"--batch-s: {args.batch_s}, accepted seconds in [0, 1e6)")
    try:
        if args.spec is not None:
            given = [o for o in _SPEC_REPLACES if getattr(args, o) != parser.get_default(o)]
            if given:
                parser.error(f"--spec: not accepted with --{given[0].replace('_', '-')}; "
                             f"give it in the spec file (base or axes)")
            plan = load_spec(args.spec)
        else:
            models = args.models or [args.design_model or args.model or "IMK-1"]
            cycles = args.cycles or [args.cycle or "flat"]
            estimators = args.estimators or [args.estimator]
            seeds = args.seeds if args.seeds is not None else [args.seed]
            named = args.vehicle in catalogue.VEHICLE_NAMES
            if args.vehicle is not None and not named:
                vehicle_path(args.vehicle, models[0])  # a missing file is named here
            base = Scenario(model=models[0], cycle=cycles[0], estimator=estimators[0],
                            controller=args.controller, noise=args.noise, seed=seeds[0],
                            rate_hz=args.rate_hz, plant=args.plant,
                            vehicle=None if named else args.vehicle, design=args.design,
                            lqi_q_int=args.lqi_q_int, lqi_r=args.lqi_r)
            plan = cli_sweep(base, models, cycles, estimators, seeds)
            if named:
                # a family's member follows each run's plant chemistry
                plan = dataclasses.replace(plan, scenarios=tuple(
                    dataclasses.replace(sc, vehicle=str(vehicle_path(args.vehicle,
                                                                     sc.resolved()[1])))
                    for sc in plan.scenarios))
                for sc in plan.scenarios:
                    vehicle_params(sc)
    except (SpecError, ValueError, FileNotFoundError) as exc:
        sys.stderr.write(f"ibev-sim: error: {exc}\n")
        return 2
    try:
        rows = sweep.run_sweep(
            plan.scenarios, args.out, jobs=args.jobs, engine=args.engine,
            stream=sys.stdout if args.json else None, quiet=args.quiet,
            scheduler=args.scheduler, param_names=plan.param_names,
            batch_s=sweep.BATCH_S if args.batch_s is None else args.batch_s)
    except sweep.SweepBusy as exc:
        sys.stderr.write(f"ibev-sim: error: {exc}\n")
        return 2
    except OSError as exc:  # no scheduler at that address (finished runs are kept)
        sys.stderr.write(f"ibev-sim: error: --scheduler {args.scheduler}: {exc}\n"
                         if args.scheduler else f"ibev-sim: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"ibev-sim: interrupted; finished runs are kept in {args.out}/"
                         f"{sweep.JOURNAL}: the same command runs the rest\n")
        return 130
    failed = [r for r in rows if r.get("error")]
    code = 1 if failed or len(rows) < len(plan.scenarios) else 0
    if not args.no_plots:
        from ibev_energy.offline import sweep_plots
        try:  # the results are written already: a figure that fails loses nothing
            paths = sweep_plots.write_plots(args.out)
        except (OSError, ValueError) as exc:
            sys.stderr.write(f"ibev-sim: error: sweep plots: {exc}\n")
            return 1
        if not args.quiet:
            where = (f"{len(paths)} in {Path(args.out) / sweep_plots.PLOTS_DIR}/" if paths
                     else "none: no parameter takes two values")
            sys.stderr.write(f"[ibev-sim] sweep plots (energy and drive quality against each "
                             f"swept parameter): {where}\n")
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
