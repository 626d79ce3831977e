"""A closed-loop run without ROS: the scenario and its vehicle, the reference and fused engines,
the per-step trace, sweeps (``ibev-sim``). Imports :mod:`ibev_energy.metrics` only."""
