"""Estimator honesty: RMS and largest error of every estimated state against the plant's truth.

Per design-model state label that is also a state of the plant, over the steps of a run:
``e_k = x_hat_k - x_k``, x_hat the estimate after the update with the sample of step k, x
the plant's true state at t_k (offline: the plant's state vector; ROS: ``plant/state`` and
``estimator/state`` of the same stamp). Labels of the design model that the plant does not
have (a flexible design on a rigid plant, battery states of an IBEV design on a simple
plant) have no true value, only the rest value ``Plant.state_as`` fills in, and are left
out (listed under ``without_truth``). The sums run in the compiled kernel
:func:`ibev_energy.metrics.dq_kernels.estimation_error_add`, the one copy used by the fused loop,
the reference engine and the monitor.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence

import numpy as np

from ibev_energy.metrics import dq_kernels as K


class EstimationError:
    """Running estimation-error statistics of one run.

    Parameters
    ----------
    design_labels : sequence of str
        The estimator's state labels, in its order.
    plant_labels : sequence of str
        The plant's state labels, in the order of the true-state vector passed to
        :meth:`add`.
    plant_units : sequence of str
        Units of ``plant_labels`` (``PlantModel.state_units``).
    """

    def __init__(self, design_labels: Sequence[str], plant_labels: Sequence[str],
                 plant_units: Sequence[str]):
        self.design_labels = tuple(design_labels)
        self.plant_labels = tuple(plant_labels)
        if len(plant_units) != len(self.plant_labels):
            raise ValueError(f"EstimationError: {len(plant_units)} plant units for "
                             f"{len(self.plant_labels)} plant labels")
        units = dict(zip(self.plant_labels, plant_units))
        self.index = np.array([self.plant_labels.index(s) if s in units else -1
                               for s in self.design_labels], dtype=np.int64)
        self.units = tuple(units.get(s, "") for s in self.design_labels)
        self.acc = np.zeros((len(self.design_labels), 3))

    def add(self, x_hat, x_true) -> None:
        """One step: estimate (design labels) and true state (plant labels), float arrays."""
        K.estimation_error_add(np.asarray(x_hat, dtype=float), np.asarray(x_true, dtype=float),
                               self.index, self.acc)

    def report(self) -> Dict[str, Dict[str, Any]]:
        """``{label: {"rms": .., "max": .., "unit": ..}}`` over the labels with a true value
        (NaN as None; a run without steps has None)."""
        out: Dict[str, Dict[str, Any]] = {}
        for i, label in enumerate(self.design_labels):
            if self.index[i] < 0:
                continue
            n = self.acc[i, 2]
            rms: Optional[float] = math.sqrt(self.acc[i, 0] / n) if n else None
            mx: Optional[float] = float(self.acc[i, 1]) if n else None
            out[label] = {"rms": rms, "max": mx, "unit": self.units[i]}
        return out

    def without_truth(self):
        """Design labels the plant has no state for (left out of :meth:`report`)."""
        return [s for s, j in zip(self.design_labels, self.index) if j < 0]
