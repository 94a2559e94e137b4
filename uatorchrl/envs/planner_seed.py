"""Make mplib's sampling-based planning reproducible: seed OMPL and the IK restarts per plan.

ManiSkill's motion-planning solver falls back to mplib's RRTConnect (OMPL) when a screw motion
fails, and mplib's IK restarts from ``pinocchio`` random configurations. mplib 0.1.1 exposes no
seed for either: OMPL seeds its generator from the clock, and pinocchio draws from C's
``rand()``, whose state depends on every earlier plan in the process. Measured here (PickCube-v1
seed 3, a wall of collision points between the TCP and a goal 25 cm away, three plans from the
same state): unseeded paths of 65, 78 and 67 waypoints; ``srand`` seeded before each plan, three
identical 64-waypoint paths; OMPL's seed alone did not make them identical (65, 73, 67), so the
variation comes through ``rand()``. So an episode with an RRTConnect keyframe is not reproducible -- nor independent of
which worker ran which seeds before it -- unless the planner is seeded before every plan.

:func:`seed_motion_planner` does that through ``ctypes``: OMPL's static
``ompl::RNG::setSeed(unsigned long)`` (exported by the ``libompl`` that mplib bundles; it
reseeds the generator from which every new planner instance draws its own seed) and libc's
``srand``. :func:`planning_seed` derives the seed of one keyframe's plan from the episode seed
and the keyframe index, so a plan depends on neither the process nor the episodes before it.

Examples:
    >>> planning_seed(7, 0) != planning_seed(7, 1) != planning_seed(8, 0)
    True
    >>> seed_motion_planner(planning_seed(7, 0))  # True where mplib's OMPL is found
    True
"""

from __future__ import annotations

import ctypes
import functools
import glob
import os
import warnings

__all__ = ["planning_seed", "seed_motion_planner"]

_OMPL_SET_SEED = "_ZN4ompl3RNG7setSeedEm"  # ompl::RNG::setSeed(unsigned long), OMPL 1.6


@functools.cache
def _seeders() -> tuple[ctypes._CFuncPtr | None, ctypes._CFuncPtr]:
    libc = ctypes.CDLL(None)
    srand = libc.srand
    srand.argtypes = [ctypes.c_uint]
    try:
        import mplib  # noqa: PLC0415
    except ImportError:
        return None, srand
    libdir = os.path.join(os.path.dirname(mplib.__file__), os.pardir, "mplib.libs")
    libs = sorted(glob.glob(os.path.join(libdir, "libompl*.so*")))
    set_seed = None
    if libs:
        # the library mplib already loaded: CDLL returns the same handle, so the same RNG state
        set_seed = getattr(ctypes.CDLL(libs[0]), _OMPL_SET_SEED, None)
    if set_seed is None:
        warnings.warn(
            f"cannot seed mplib's OMPL planner (no {_OMPL_SET_SEED} in {libs or libdir}): "
            "episodes with RRTConnect keyframes may not reproduce",
            RuntimeWarning,
            stacklevel=3,
        )
        return None, srand
    set_seed.argtypes = [ctypes.c_ulong]
    set_seed.restype = None
    return set_seed, srand


def planning_seed(episode_seed: int, keyframe: int) -> int:
    """The seed of the plan of ``keyframe`` in episode ``episode_seed``: in ``[1, 2**31 - 1]``
    (OMPL refuses 0; ``srand`` takes an unsigned int)."""
    return (int(episode_seed) * 1_000_003 + int(keyframe)) % (2**31 - 1) + 1


def seed_motion_planner(seed: int) -> bool:
    """Seed OMPL's generator and C's ``rand()`` (pinocchio's random IK restarts) with ``seed``.

    Returns:
        Whether OMPL was seeded (``False``: only ``rand()``; a warning said why, once).
    """
    if not 1 <= int(seed) < 2**32:
        raise ValueError(f"a planner seed must lie in [1, 2**32), got {seed}")
    set_seed, srand = _seeders()
    srand(int(seed))
    if set_seed is None:
        return False
    set_seed(int(seed))
    return True
