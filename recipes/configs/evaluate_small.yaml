# `make evaluate`: a small end-to-end run of the shipped checkpoint (a few minutes on 2 cores):
# 2 tasks x 5 held-out test seeds x 3 strategies, 2 collector workers. Keys: `uatorchrl evaluate --help`.
selector_file: checkpoints/calibration/selector.json
tasks: [PickCube-v1, PushCube-v1]
episodes: 5
collector:
  workers: 2
  max_keyframes: 10
out: outputs/evaluate_small
