# Temperatures of the shipped checkpoint on 25 calibration demos per task (the paper's setting):
# the defaults. Keys, types and defaults: `uatorchrl calibrate --help` (uatorchrl/config.py,
# CalibrateConfig); e.g. `uatorchrl calibrate per_head=true out=outputs/per_head`.
{}
