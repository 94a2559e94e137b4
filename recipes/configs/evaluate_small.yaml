# `make evaluate`: a small end-to-end run of the shipped checkpoint (a few minutes on 2 cores).
checkpoint: checkpoints/policy.pt
tasks: [PickCube-v1, PushCube-v1]
strategies: [greedy, ua-uncalibrated, ua-calibrated]
episodes: 5
workers: 2
max_keyframes: 12
out: outputs/evaluate_small
