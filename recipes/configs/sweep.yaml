# Cross-validated choice of the selector on the calibration split (5 folds, tau 1.5-7 voxels):
# the defaults. Keys: `uatorchrl sweep --help` (uatorchrl/config.py, SweepConfig); e.g.
# `uatorchrl sweep search_sizes=[10,20]` adds Algorithm 2's candidates.
{}
