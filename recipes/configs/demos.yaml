# Expert keyframe demonstrations. Keys: `uatorchrl demos --help` (uatorchrl/config.py, DemosConfig).
# The ten-task data: `uatorchrl demos split=train episodes=80`, then `split=calib episodes=25`.
tasks: [all]
split: train
episodes: 80
