# The ten-task checkpoint's training run (docs/model-card.md, "The ten-task run"). Keys, types and
# defaults: `uatorchrl train --help` (uatorchrl/config.py, TrainConfig).
tasks: [all]
model:
  name: cpu            # 48^3 grid, PerAct's conv decoder
steps: 6000
batch: 8
lr: 5.0e-4
lr_schedule: cosine
warmup: 200
bf16: true
snapshots: [0.25, 0.5]  # policy_step<N>.pt at 25 % and 50 % of the steps (the quality curve)
val_every: 250        # ~400 held-out keyframes: a validation pass costs ~30 s
out: runs/ten_task
