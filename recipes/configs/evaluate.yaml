# The study (docs/results.md): every task of the shipped checkpoint x 50 held-out test seeds x
# the three strategies, paired. The keys, types and defaults: `uatorchrl evaluate --help`
# (uatorchrl/config.py, EvaluateConfig); only what differs from the defaults is set here.
# The shipped checkpoint is the ten-task model (checkpoints/policy.pt, docs/model-card.md); the
# six-task study ran this file on checkpoints/six_task/ (docs/studies/six-task.md).
selector_file: checkpoints/calibration/selector.json   # the selector chosen for the checkpoint
collector:
  workers: 2          # MultiSyncCollector with two envs
  max_keyframes: 10   # 2x the longest six-task demo (5 keyframes); the env's budget stays 25
  # the ten-task studies' rule, 2x each task's longest train demo, where it is above 10 (the
  # other tasks keep 10, so the six-task study's episodes are unchanged)
  max_keyframes_per_task: {PullCubeTool-v1: 12, PegInsertionSide-v1: 14, StackPyramid-v1: 16}
  # branching: true   # one worker pool for all tasks and strategies, the strategies sharing
  #                   # each episode until their actions differ: the same rows, faster
out: outputs/evaluate
