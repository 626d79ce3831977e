"""``ibev-linearize``: print a model's linear design matrices (linearized or as printed)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import List, Optional

import numpy as np

from .models import MODEL_NAMES, check_model_name


def load_params_file(path: str):
    """``load_params(path)``; every failure a ``ValueError`` naming the file and the item.

    A malformed YAML file names the line and column; a value out of range names the
    field, the value and the accepted range (the parameter dataclasses' validation).
    """
    import yaml

    from .params import load_params
    try:
        return load_params(path)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "?"
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ValueError(f"--params {path}: malformed YAML at {where}: {problem}") from None
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        raise ValueError(f"--params {path}: cannot be read ({exc.strerror or exc})") from None
    except (ValueError, TypeError) as exc:
        raise ValueError(f"--params {path}: {exc}") from None


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="ibev-linearize",
        description="Linear model of an IBEV variant: A, B, C, operating point, state names "
                    "and units. --source linearized (default) linearizes the reconstructed "
                    "nonlinear plant at steady cruise; --source paper gives the matrices "
                    "printed in the paper, as printed (reading fixes listed; --fixed applies "
                    "them).")
    ap.add_argument("--model", required=True, help=f"one of: {', '.join(MODEL_NAMES)}")
    ap.add_argument("--source", default="linearized", choices=("linearized", "paper"))
    ap.add_argument("--speed-kmh", type=float, default=60.0,
                    help="cruise speed of the operating point (linearized only)")
    ap.add_argument("--params", default=None,
                    help="parameter YAML (default: the matching molina_itb3 set)")
    ap.add_argument("--fixed", action="store_true",
                    help="paper source: apply the reading fixes of paper-consistency.md")
    ap.add_argument("--reduced", action="store_true",
                    help="drop the pure-integrator states listed in 'excluded'")
    ap.add_argument("--json", action="store_true", help="print JSON (else a readable table)")
    ap.add_argument("--out", default=None, help="also write the JSON to this file")
    return ap


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point; returns the exit status (2 on a bad model name or arguments)."""
    args = _parser().parse_args(argv)
    try:
        check_model_name(args.model)
    except ValueError as exc:
        print(f"ibev-linearize: error: {exc}", file=sys.stderr)
        return 2
    from .linearize import linearize, paper_matrices

    if args.source == "paper":
        lin = paper_matrices(args.model, fixed=args.fixed)
    else:
        params = None
        if args.params:
            try:
                params = load_params_file(args.params)
            except ValueError as exc:
                print(f"ibev-linearize: error: {exc}", file=sys.stderr)
                return 2
        lin = linearize(args.model, params, speed_kmh=args.speed_kmh)
    if args.reduced:
        lin = lin.reduced()
    text = json.dumps(lin.to_dict(), indent=1)
    if args.out:
        lin.save(args.out)  # the file form of docs/linear_model.md, the same text
    if args.json:
        try:
            print(text)
        except BrokenPipeError:  # e.g. piped into head
            return 0
    else:
        with np.printoptions(precision=5, suppress=False, linewidth=160):
            text = "\n".join([
                f"{lin.model} ({lin.source}), output {lin.output_name}",
                "states: " + ", ".join(f"{n} [{u}]" for n, u in
                                       zip(lin.state_names, lin.state_units)),
                f"x_op = {lin.x_op}  u_op = {lin.u_op}",
                f"A =\n {lin.A}", f"B = {lin.B}", f"C = {lin.C}",
                "excluded: " + (", ".join(lin.excluded) or "none")]
                + [f"- {n}" for n in lin.notes + lin.fixes])
        try:
            print(text)
        except BrokenPipeError:  # e.g. piped into head
            return 0
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
