"""Train the PerAct-style voxel actor by behaviour cloning on expert keyframe demos (resumable).

Loads the keyframes of every task in ``tasks`` from ``<demos>/<task>/<split>/``, holds out
``val_fraction`` of the episodes for validation, trains with PerAct's loss and SE(3)
augmentation, logs through a torchrl logger under ``<out>/logs``, checkpoints ``<out>/checkpoint.pt``
atomically (``resume=true`` continues it exactly), exports ``<out>/policy.pt`` (and
``policy_step<N>.pt`` at the ``snapshots`` fractions) and draws ``<out>/learning_curve.png``.

Usage (the same as ``uatorchrl train``; keys: ``--help``)::

    python recipes/train.py                                   # recipes/configs/train.yaml: ten tasks
    python recipes/train.py "tasks=[PickCube-v1]" steps=2000 out=runs/pick
    python recipes/train.py out=runs/pick steps=4000 resume=true
    python recipes/train.py model.name=peract device=cuda out=runs/peract
"""

from __future__ import annotations

import sys

from uatorchrl.cli import parse, report_errors
from uatorchrl.training.learning_curve import plot_learning_curve
from uatorchrl.training.trainer import train


@report_errors
def main(argv: list[str] | None = None) -> int:
    cfg = parse("train", argv)  # TrainConfig: recipes/configs/train.yaml + overrides
    result = train(cfg)
    print(f"step {result['step']}; policy {result['policy']}; val {result['val']}")
    for path in result["snapshots"]:
        print(f"snapshot {path}")
    print(f"learning curve: {plot_learning_curve(cfg.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
