# The study (docs/results.md): every task of the shipped checkpoint x 50 held-out test seeds x
# the three strategies, paired. The keys, types and defaults: `uatorchrl evaluate --help`
# (uatorchrl/config.py, EvaluateConfig); only what differs from the defaults is set here.
selector_file: checkpoints/calibration/selector.json   # uatorchrl sweep's choice of tau
collector:
  workers: 2          # MultiSyncCollector with two envs
  max_keyframes: 10   # 2x the longest six-task demo (5 keyframes); the env's budget stays 25
  # branching: true   # one worker pool for all tasks and strategies, the strategies sharing
  #                   # each episode until their actions differ: the same rows, faster
out: outputs/evaluate
