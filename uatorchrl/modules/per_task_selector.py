"""Per-task selector settings: each task deploys its own neighbourhood.

A user calibrates for *their* target task on that task's calibration data, so the choice of
neighbourhood (method, ``tau``, ...) belongs to the task as its temperature does.
:class:`PerTaskSelector` holds one :class:`~uatorchrl.modules.selector.UncertaintyAwareSelector`
per task and runs, for every batch element, the selector of the task named in the tensordict
(``"task"``, as :class:`~uatorchrl.modules.temperature.TemperatureScaler` picks ``T``). A task
missing from the table is an error, or -- with ``missing="greedy"`` -- deployed greedily with a
warning; never a silent default.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> sel = PerTaskSelector.from_table({
    ...     "PushCube-v1": {"method": "exact", "tau": 5.0},
    ...     "PickCube-v1": {"method": "greedy"},
    ... })
    >>> td = TensorDict({"scaled_logits": {"translation": torch.randn(2, 8, 8, 8),
    ...     "rotation": torch.randn(2, 3, 72), "gripper": torch.randn(2, 2),
    ...     "collision": torch.randn(2, 2)}}, batch_size=[2])
    >>> td["task"] = ["PushCube-v1", "PickCube-v1"]
    >>> out = sel(td)
    >>> out["action_index", "translation"].shape
    torch.Size([2, 3])
    >>> bool((out["action_index", "translation"][1] == out["action_index", "greedy_translation"][1]).all())
    True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

from uatorchrl.heads import TASK_KEY
from uatorchrl.modules.selector import UncertaintyAwareSelector
from uatorchrl.modules.temperature import read_task_names

__all__ = ["PerTaskSelector"]

Missing = Literal["error", "greedy"]


class PerTaskSelector(TensorDictModuleBase):
    """One :class:`~uatorchrl.modules.selector.UncertaintyAwareSelector` per task (module doc).

    Args:
        selectors: task name -> its selector. All must read the same logits and discrete heads
            (so that every task writes the same keys).
        missing: what a task outside the table gets: ``"error"`` (default, a ``KeyError`` naming
            the tasks the table has) or ``"greedy"`` (the argmax, with a warning once per task).
        task_key: where the task name is read (a string for the batch, or one per element).

    Raises:
        ValueError: an empty table, selectors of different logits or heads, a bad ``missing``.
    """

    def __init__(
        self,
        selectors: Mapping[str, UncertaintyAwareSelector],
        *,
        missing: Missing = "error",
        task_key: NestedKey = TASK_KEY,
    ) -> None:
        super().__init__()
        if not selectors:
            raise ValueError("PerTaskSelector needs at least one task's selector")
        if missing not in ("error", "greedy"):
            raise ValueError(f"missing must be 'error' or 'greedy', got {missing!r}")
        first = next(iter(selectors.values()))
        for task, sel in selectors.items():
            if (
                sel.in_keys[: 1 + len(sel.discrete_heads)]
                != first.in_keys[: 1 + len(first.discrete_heads)]
            ):
                raise ValueError(
                    f"{task}'s selector reads {sel.in_keys}, {next(iter(selectors))}'s "
                    f"{first.in_keys}: build every task's selector on the same logits_key and "
                    "discrete_heads"
                )
        self.selectors = torch.nn.ModuleDict(dict(selectors))
        self.missing = missing
        self.task_key = unravel_key(task_key)
        self._greedy = UncertaintyAwareSelector(
            method="greedy",
            grid_size=first.grid_size,
            logits_key=first.in_keys[0][:-1],
            discrete_heads=first.discrete_heads,
        )
        self._warned: set[str] = set()
        keys = [k for s in self.selectors.values() for k in s.in_keys]
        self.in_keys = list(dict.fromkeys(keys)) + [self.task_key]
        self.out_keys = list(first.out_keys)

    @classmethod
    def from_table(
        cls,
        table: Mapping[str, Mapping[str, Any]],
        *,
        grid_size: int | tuple[int, int, int] | None = None,
        logits_key: NestedKey = "scaled_logits",
        missing: Missing = "error",
        task_key: NestedKey = TASK_KEY,
    ) -> PerTaskSelector:
        """From ``{task: UncertaintyAwareSelector keyword arguments}`` (``method``, ``tau``,
        ``distance``, ``beta``, ``tau_cm``, ...); a bad setting raises ``ValueError`` naming the
        task."""
        selectors = {}
        for task, settings in table.items():
            try:
                selectors[task] = UncertaintyAwareSelector(
                    **dict(settings), grid_size=grid_size, logits_key=logits_key
                )
            except (TypeError, ValueError) as err:
                raise ValueError(f"{task}'s selector settings {dict(settings)}: {err}") from err
        return cls(selectors, missing=missing, task_key=task_key)

    @property
    def tasks(self) -> list[str]:
        """The tasks the table holds."""
        return list(self.selectors.keys())

    def selector_for(self, task: str) -> UncertaintyAwareSelector:
        """The selector ``task`` deploys (the greedy one for a missing task under
        ``missing="greedy"``)."""
        if task in self.selectors:
            return self.selectors[task]
        if self.missing == "error":
            raise KeyError(
                f"task {task!r} has no selector settings (the table holds {self.tasks}); add it "
                "to the deployment profile, or pass missing='greedy' to deploy it greedily"
            )
        if task not in self._warned:
            self._warned.add(task)
            warnings.warn(
                f"task {task!r} has no selector settings; deploying it greedily (argmax)",
                stacklevel=3,
            )
        return self._greedy

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        names, shape = read_task_names(tensordict, self.task_key)
        if len(set(names)) == 1:  # one task for the whole batch: no split
            return self.selector_for(names[0])(tensordict)
        n = math.prod(shape)
        flat = tensordict.reshape(n)
        groups: dict[str, list[int]] = {}
        for i, name in enumerate(names):
            groups.setdefault(name, []).append(i)
        out: dict[Any, torch.Tensor] = {}
        for name, rows in groups.items():
            idx = torch.tensor(rows)
            res = self.selector_for(name)(flat[idx])
            for key in self.out_keys:
                value = res.get(key)
                if key not in out:
                    out[key] = value.new_empty((n, *value.shape[1:]))
                out[key][idx] = value
        for key, value in out.items():
            tensordict.set(key, value.reshape(*shape, *value.shape[1:]))
        return tensordict

    def extra_repr(self) -> str:
        return f"tasks={self.tasks}, missing={self.missing!r}"
