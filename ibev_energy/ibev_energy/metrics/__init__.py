"""Run metrics shared by every producer of a report: the energy indices, the drive-quality
rules and their compiled kernels, the estimation error (pure; imports no other subpackage)."""
