# The study (docs/results.md): every task of the shipped checkpoint x 50 held-out test seeds x
# the three strategies, paired. Override any key on the command line: key=value.
checkpoint: checkpoints/policy.pt
temperatures: null          # null: <checkpoint dir>/calibration/temperatures.json
selector: checkpoints/calibration/selector.json   # recipes/sweep.py output: tau/distance/selection; null: the values below
tasks: null                 # null: the tasks the checkpoint was trained on
strategies: [greedy, ua-uncalibrated, ua-calibrated]
episodes: 50                # test seeds per task (the same seeds for every strategy)
split: test
seed_offset: 0              # first seed inside the split
tau: 5.0                    # used when selector is null: neighbourhood radius (voxels), the released setting
distance: euclidean         # euclidean: |a - a'| < tau; squared: |a - a'|^2 < tau
selection: exact            # exact: Algorithm 1; sparse: Algorithm 2 (search_size = D)
search_size: null
workers: 2                  # 1: torchrl Collector; more: MultiSyncCollector
max_keyframes: 10           # collector max_frames_per_traj: 2x the longest demo (5 keyframes); the env budget stays 25
cameras: default
out: outputs/evaluate
threads: 1                  # torch threads of the main process
bootstrap: 10000
progress: true
collector: {}               # extra collector kwargs, e.g. {backend: ray} on a cluster
