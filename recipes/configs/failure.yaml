# The uncertainty report of the ten-task study (docs/uncertainty.md): the success predictor
# fitted on calib-split rollouts (`uatorchrl evaluate split=calib out=outputs/calib`), judged on
# the test-split rollouts (`uatorchrl evaluate`, out=outputs/evaluate). Keys, types and
# defaults: `uatorchrl failure --help` (uatorchrl/config.py, FailureConfig); e.g.
# `uatorchrl failure conformal.checkpoint=runs/ten/policy.pt` adds the conformal voxel sets.
calib: outputs/calib
test: outputs/evaluate
out: outputs/failure
