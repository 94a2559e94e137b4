"""The process that stepped an env, on every frame: :class:`WorkerPid`.

An evaluation's envs run in collector workers (local processes, or Ray actors on other nodes);
with this transform each frame says which process produced it, so the results of a run that
should have spread over workers show that it did (``run_episodes`` puts it on every result as
``"worker_pid"``).

Examples:
    >>> import os
    >>> from tensordict import TensorDict
    >>> t = WorkerPid()
    >>> int(t._call(TensorDict())["worker_pid"]) == os.getpid()
    True
"""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

__all__ = ["WORKER_PID_KEY", "WorkerPid"]

WORKER_PID_KEY = "worker_pid"
"""``[1]`` int64 written by :class:`WorkerPid`: the process id of the env's worker."""


class WorkerPid(Transform):
    """Writes ``"worker_pid"`` (``[1]`` int64, the stepping process's id) at every reset and
    step: ``TransformedEnv(env, WorkerPid())``."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[WORKER_PID_KEY])

    def _pid(self, td: TensorDictBase) -> TensorDictBase:
        return td.set(WORKER_PID_KEY, torch.tensor([os.getpid()], dtype=torch.int64))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._pid(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._pid(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[WORKER_PID_KEY] = Unbounded(shape=(1,), dtype=torch.int64)
        return observation_spec
