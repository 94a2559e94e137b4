"""A keyframe observation of random points, in the shape the keyframe env returns (for policy
tests that need no simulation)."""

from __future__ import annotations

import torch
from tensordict import TensorDict


def random_observation(tasks: list[str], instructions: list[str], points: int = 256, seed: int = 0):
    """``len(tasks)`` observations of ``points`` random valid points in the unit box."""
    n = len(tasks)
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": torch.rand(n, points, 3, generator=g),
                    "rgb": torch.randint(0, 255, (n, points, 3), generator=g, dtype=torch.uint8),
                    "valid": torch.ones(n, points, dtype=torch.bool),
                },
                "proprio": torch.zeros(n, 4),
                "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]] * n),
            },
            "language_instruction": list(instructions),
            "task": list(tasks),
        },
        batch_size=[n],
    )
