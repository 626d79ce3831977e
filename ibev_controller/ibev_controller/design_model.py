"""The controller's view of the linear model: model names, speed twins, printed matrices.

The design code takes the project's one linear model type,
``ibev_msgs_py.linear_model.LinearModel`` (deviation form; ``c_abs`` is the absolute
offset; file form: docs/linear_model.md), from any producer: ``ibev_plant.linearize``, a
model file, or the paper's printed matrices (:func:`from_printed`, which imports
``ibev_msgs_py.paper`` lazily). ``LinearModel.coerce`` turns a dict or object with those
fields into one.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ibev_msgs_py.catalogue import SPEED_MODELS, TORQUE_MODELS, TWIN
from ibev_msgs_py.linear_model import LinearModel

__all__ = ["SPEED_MODELS", "TORQUE_MODELS", "speed_twin", "from_printed", "labels_index"]


def speed_twin(name: str) -> str:
    """Speed-mode model sharing A and B with ``name`` (``IMT-1`` -> ``IMK-1``); any other
    name, a user's model included, maps to itself."""
    return TWIN.get(name, name)


def from_printed(name: str, fixed: bool = True) -> LinearModel:
    """The paper's printed matrices for ``name`` as a :class:`LinearModel`.

    Torque models (SMT/IMT) use their speed twin's A and B with ``C_torque``. The printed
    SMK matrices have volts as input, the IMK ones the rescaled states of the paper: such
    designs are for gain comparison, never for closing the loop on our plant.
    ``excluded`` is left empty: the design detects pure integrators itself.
    """
    from ibev_msgs_py import paper  # lazy: data package written by another helper

    pm = paper.printed_model(speed_twin(name), fixed=fixed)
    kind = "torque" if name in TORQUE_MODELS else "speed"
    C = pm["C_torque"] if kind == "torque" else pm["C_speed"]
    if C is None:
        raise ValueError(f"name: {name!r} has no printed torque output row")
    n = np.asarray(pm["A"]).shape[0]
    # design about the origin of the printed (rescaled) coordinates: x_op = 0, c = 0
    # (the printed operating point is informational; these designs never close a loop)
    return LinearModel(
        A=pm["A"], B=pm["B"], C=C, c=np.zeros(n), x_op=np.zeros(n), u_op=0.0,
        state_names=pm["state_names"], source="paper", model=name, output_kind=kind,
        notes=list(pm.get("notes", [])) + list(pm.get("fixes", [])))


def labels_index(names: Sequence[str], wanted: Sequence[str]) -> list:
    """Indices of ``wanted`` labels inside ``names`` (raises naming the missing label)."""
    out = []
    for w in wanted:
        if w not in names:
            raise ValueError(f"state label {w!r} not in {list(names)}")
        out.append(list(names).index(w))
    return out
