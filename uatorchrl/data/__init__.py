"""Expert keyframe demonstrations: recording, storage, loading."""

from uatorchrl.data.demos import (
    DemoGenerationError,
    DemoSummary,
    DemoWriter,
    generate_demos,
    load_demos,
    load_episodes,
    load_manifest,
)
from uatorchrl.data.splits import (
    CALIB_EPISODES,
    SPLIT_SEED_BASE,
    SPLITS,
    split_of_seed,
    split_seeds,
)

__all__ = [
    "CALIB_EPISODES",
    "SPLITS",
    "SPLIT_SEED_BASE",
    "DemoGenerationError",
    "DemoSummary",
    "DemoWriter",
    "generate_demos",
    "load_demos",
    "load_episodes",
    "load_manifest",
    "split_of_seed",
    "split_seeds",
]
