"""Per-task temperature scaling of a voxel actor's logits, as a TensorDict module.

The paper calibrates a pre-trained, task-conditioned policy for each target task separately:
``T`` is fitted on that task's calibration demos (:func:`~uatorchrl.modules.temperature_fit.fit_temperature`)
and the deployed probabilities are ``softmax(logits / T)``. :class:`TemperatureScaler` holds one
temperature per task (shared by all heads, as in the paper, or one per head) and divides each
head's *raw* logits by the temperature of the task named in ``tensordict["task"]`` -- once:
the authors' released code (BobWu1998/uncertainty_quant_peract) softmaxes, divides and
softmaxes again, which flattens a
10^6-way distribution to near uniform.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from uatorchrl.modules.temperature import TemperatureScaler
    >>> scaler = TemperatureScaler(heads=["gripper"], temperatures={"open_drawer": 2.0})
    >>> td = TensorDict({("logits", "gripper"): torch.tensor([4.0, 0.0]), "task": "open_drawer"})
    >>> scaler(td)["scaled_logits", "gripper"]
    tensor([2., 0.])
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key, unravel_key_list

from uatorchrl.fileformat import read_format_file
from uatorchrl.heads import HEADS, LOGITS_KEY, SCALED_LOGITS_KEY, TASK_KEY, check_head

if TYPE_CHECKING:  # imported lazily at run time: calibration imports stay optional here
    from uatorchrl.modules.temperature_fit import TemperatureFit

__all__ = ["TemperatureScaler"]

FILE_FORMAT = "uatorchrl-temperatures"
FILE_VERSION = 1
_FIT_FIELDS = ("converged", "nll_before", "nll_after", "ece_before", "ece_after", "n_samples")


def read_task_names(
    tensordict: TensorDictBase, key: NestedKey = TASK_KEY
) -> tuple[list[str], tuple[int, ...]]:
    """The task name(s) under ``key``: ``([name], ())`` for one name for the whole batch, else
    one name per batch element (flattened) and the batch shape.

    Raises:
        KeyError: no task name under ``key``.
        ValueError: neither a string nor one string per batch element.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(batch_size=[2])
        >>> td["task"] = ["PickCube-v1", "PushCube-v1"]
        >>> read_task_names(td)
        (['PickCube-v1', 'PushCube-v1'], (2,))
    """
    key = unravel_key(key)
    if key not in tensordict.keys(include_nested=True, leaves_only=False):
        raise KeyError(
            f"no task name under {key!r}; set tensordict[{key!r}] = '<task name>' (one "
            "name, or one per batch element) before the module runs"
        )
    raw = tensordict.get(key)
    if isinstance(raw, NonTensorStack):
        raw = raw.tolist()
    elif isinstance(raw, NonTensorData):
        raw = raw.data
    batch = tuple(tensordict.batch_size)
    if isinstance(raw, str):
        return [raw], ()
    if isinstance(raw, (list, tuple)):
        names, shape = _flatten_names(raw)
        if shape == batch and all(isinstance(n, str) for n in names):
            return names, batch
    raise ValueError(
        f"the task under {key!r} must be a string or one string per batch element (batch "
        f"size {list(batch)}), got {_describe(raw)}"
    )


class TemperatureScaler(TensorDictModuleBase):
    """Divide each head's logits by the calibrated temperature of the tensordict's task.

    Reads ``("logits", head)`` for every head and the task name under ``"task"``; writes
    ``("scaled_logits", head) = logits / T[task]`` (and, if ``temperature_key`` is given, the
    temperature used: ``[*B]`` in shared mode, ``[*B, n_heads]`` in per-head mode, float64).

    The task name is a ``str`` (or ``NonTensorData``) for an unbatched tensordict; a batched one
    may hold one name for the whole batch or one per element (a ``NonTensorStack`` or a list,
    e.g. from ``torch.stack`` of unbatched tensordicts) -- elements may be different tasks.
    ``T`` broadcasts over each head's trailing (event) dims.

    A task with no temperature gets ``T = 1`` with a warning (once per task name), or a
    ``KeyError`` when ``strict=True``.

    State: the buffer ``log_temperature`` (``[n_tasks, n_heads]`` per-head, ``[n_tasks, 1]``
    shared, float64) plus the task names and fit reports in the module's extra state, so
    ``state_dict()`` / ``load_state_dict()`` round-trip (also into a fresh module with no
    tasks). :meth:`save` / :meth:`load` use a small JSON file.

    Args:
        heads: the heads to scale (a subset of :data:`~uatorchrl.heads.HEADS`).
        per_head: one temperature per head instead of one shared by all heads (the paper).
        temperatures: initial ``{task: T}`` (shared) or ``{task: T or {head: T}}`` (per-head).
        strict: raise ``KeyError`` for a task with no temperature instead of using ``T = 1``.
        in_keys: the logits keys, one per head (default ``[("logits", h) for h in heads]``);
            the module's ``in_keys`` are these plus ``task_key``.
        out_keys: the output keys, one per head (default ``[("scaled_logits", h) ...]``).
        task_key: where the task name is read (default ``"task"``).
        temperature_key: if given, where the temperature used is written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> scaler = TemperatureScaler(heads=["translation", "gripper"],
        ...                            temperatures={"a": 2.0, "b": 4.0})
        >>> td = TensorDict({("logits", "translation"): torch.ones(2, 3, 3, 3),
        ...                  ("logits", "gripper"): torch.ones(2, 2)}, batch_size=[2])
        >>> td["task"] = ["a", "b"]  # a different task per batch element
        >>> out = scaler(td)
        >>> out["scaled_logits", "gripper"]
        tensor([[0.5000, 0.5000],
                [0.2500, 0.2500]])
        >>> out["scaled_logits", "translation"].shape
        torch.Size([2, 3, 3, 3])
    """

    def __init__(
        self,
        heads: Sequence[str] = HEADS,
        per_head: bool = False,
        temperatures: Mapping[str, float | Mapping[str, float]] | None = None,
        strict: bool = False,
        *,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        task_key: NestedKey = TASK_KEY,
        temperature_key: NestedKey | None = None,
    ) -> None:
        super().__init__()
        if isinstance(heads, str):
            heads = [heads]
        heads = tuple(dict.fromkeys(heads))
        if not heads:
            raise ValueError(f"heads is empty; pass at least one of {HEADS}")
        for h in heads:
            check_head(h)
        logits_keys = unravel_key_list(
            list(in_keys) if in_keys is not None else [(LOGITS_KEY, h) for h in heads]
        )
        scaled_keys = unravel_key_list(
            list(out_keys) if out_keys is not None else [(SCALED_LOGITS_KEY, h) for h in heads]
        )
        for name, keys in (("in_keys", logits_keys), ("out_keys", scaled_keys)):
            if len(keys) != len(heads):
                raise ValueError(
                    f"{name} must hold one key per head ({len(heads)} for {heads}), got "
                    f"{len(keys)}: {keys}"
                )
        self.heads: tuple[str, ...] = heads
        self.per_head = bool(per_head)
        self.strict = bool(strict)
        self.task_key = unravel_key(task_key)
        self.temperature_key = None if temperature_key is None else unravel_key(temperature_key)
        self._logits_keys = logits_keys
        self._scaled_keys = scaled_keys
        self.in_keys = [*logits_keys, self.task_key]
        self.out_keys = [*scaled_keys] + (
            [self.temperature_key] if self.temperature_key is not None else []
        )
        # log T: positive by construction, and exact round trips through float64.
        self.register_buffer("log_temperature", torch.zeros(0, self._n_cols, dtype=torch.float64))
        self._task_names: list[str] = []
        self._task_index: dict[str, int] = {}
        self._fits: dict[str, dict[str, Any]] = {}
        self._warned: set[str] = set()
        for task, t in (temperatures or {}).items():
            self.set_temperature(task, t)

    # -----------------------------------------------------------------------------------------
    # Temperatures
    # -----------------------------------------------------------------------------------------

    @property
    def _n_cols(self) -> int:
        return len(self.heads) if self.per_head else 1

    @property
    def tasks(self) -> tuple[str, ...]:
        """Names of the tasks that have a temperature, in insertion order."""
        return tuple(self._task_names)

    def set_temperature(self, task: str, temperature: float | Mapping[str, float]) -> None:
        """Set (or replace) the temperature of ``task``.

        Args:
            task: the task name, as it appears under ``tensordict["task"]``.
            temperature: shared mode: one float. Per-head mode: one float for every head, or
                ``{head: T}`` with every head.

        Raises:
            ValueError: an empty task name, a non-positive / NaN / inf ``T``, a dict in shared
                mode, or a per-head dict with missing or unknown heads.

        Examples:
            >>> scaler = TemperatureScaler(heads=["gripper", "collision"], per_head=True)
            >>> scaler.set_temperature("push", {"gripper": 2.0, "collision": 0.5})
            >>> {h: round(t, 12) for h, t in scaler.temperature("push").items()}
            {'gripper': 2.0, 'collision': 0.5}
            >>> scaler.set_temperature("push", -1.0)
            Traceback (most recent call last):
            ...
            ValueError: temperature of task 'push' must be a finite number > 0, got -1.0
        """
        if not isinstance(task, str) or not task:
            raise ValueError(f"task must be a non-empty string, got {task!r}")
        row = self._temperature_row(task, temperature)
        log_t = torch.tensor(
            [math.log(t) for t in row],
            dtype=self.log_temperature.dtype,
            device=self.log_temperature.device,
        )
        if task in self._task_index:
            self.log_temperature[self._task_index[task]] = log_t
        else:
            self._task_index[task] = len(self._task_names)
            self._task_names.append(task)
            self.log_temperature = torch.cat([self.log_temperature, log_t[None]])
        # A manual value no longer comes from the recorded fit.
        self._fits.pop(task, None)
        self._warned.discard(task)

    def _temperature_row(self, task: str, temperature: Any) -> list[float]:
        if isinstance(temperature, Mapping):
            if not self.per_head:
                raise ValueError(
                    f"temperature of task {task!r} is a per-head dict, but this scaler shares "
                    "one T over all heads; pass one float, or construct it with per_head=True"
                )
            unknown = [h for h in temperature if h not in self.heads]
            missing = [h for h in self.heads if h not in temperature]
            if unknown or missing:
                raise ValueError(
                    f"per-head temperature of task {task!r} must give exactly the heads "
                    f"{list(self.heads)}; unknown: {unknown}, missing: {missing}"
                )
            return [
                _check_t(temperature[h], f"temperature of task {task!r}, head {h!r}")
                for h in self.heads
            ]
        t = _check_t(temperature, f"temperature of task {task!r}")
        return [t] * self._n_cols

    def temperature(self, task: str) -> float | dict[str, float]:
        """The temperature of ``task``: a float (shared) or ``{head: T}`` (per-head).

        Raises:
            KeyError: ``task`` has no temperature.

        Examples:
            >>> round(TemperatureScaler(temperatures={"push": 2.5}).temperature("push"), 12)
            2.5
        """
        if task not in self._task_index:
            raise KeyError(
                f"task {task!r} has no temperature (known tasks: {list(self._task_names)}); "
                "fit it with .fit()/.fit_model() or set it with .set_temperature()"
            )
        # exp(log T) may differ from the T that was set in the last ulp (~1e-16 relative).
        row = self.log_temperature[self._task_index[task]].exp().tolist()
        return dict(zip(self.heads, row, strict=True)) if self.per_head else row[0]

    @property
    def fits(self) -> dict[str, dict[str, Any]]:
        """``{task: {converged, nll_before, nll_after, ece_before, ece_after, n_samples}}`` of fitted tasks."""
        return {k: dict(v) for k, v in self._fits.items()}

    # -----------------------------------------------------------------------------------------
    # Fitting
    # -----------------------------------------------------------------------------------------

    def fit(
        self,
        task: str,
        logits: Mapping[str, torch.Tensor],
        target: Mapping[str, torch.Tensor],
        **kwargs: Any,
    ) -> TemperatureFit:
        """Fit ``task``'s temperature on cached logits and store it.

        Args:
            task: the task name.
            logits: head -> raw logits of the task's calibration set.
            target: head -> labels.
            **kwargs: passed to :func:`~uatorchrl.modules.temperature_fit.fit_temperature`
                (``rtol``, ``max_iter``, ``n_bins``, ``compute_ece``, ...).

        Returns:
            The :class:`~uatorchrl.modules.temperature_fit.TemperatureFit`.

        Raises:
            ValueError: a head of this scaler is missing in per-head mode, no head of this
                scaler is in ``logits``, or any error of ``fit_temperature``.

        Examples:
            >>> import torch
            >>> g = torch.Generator().manual_seed(0)
            >>> z = 4 * torch.randn(500, 2, generator=g)
            >>> y = torch.distributions.Categorical(logits=z / 2).sample()
            >>> scaler = TemperatureScaler(heads=["gripper"])
            >>> report = scaler.fit("push", {"gripper": z}, {"gripper": y})
            >>> abs(scaler.temperature("push") - report.temperature) < 1e-12, report.converged
            (True, True)
        """
        from uatorchrl.modules.temperature_fit import fit_temperature

        if "per_head" in kwargs or "heads" in kwargs:
            raise ValueError(
                "per_head and heads are set by the scaler; construct it with the ones you want"
            )
        keys = list(logits.keys())
        present = [h for h in self.heads if h in keys]
        missing = [h for h in self.heads if h not in keys]
        if not present:
            raise ValueError(
                f"logits hold none of this scaler's heads {list(self.heads)} (got {keys})"
            )
        if self.per_head and missing:
            raise ValueError(
                f"per-head fitting needs logits for every head; missing {missing}. Pass them, "
                f"or construct the scaler with heads={present}"
            )
        result = fit_temperature(logits, target, per_head=self.per_head, heads=present, **kwargs)
        t = result.temperature
        if self.per_head:
            t = {h: t[h] for h in self.heads}
        self.set_temperature(task, t)
        self._fits[task] = {k: _plain(getattr(result, k)) for k in _FIT_FIELDS}
        return result

    def fit_model(
        self,
        task: str,
        model: torch.nn.Module,
        demos: Iterable[TensorDictBase],
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        translation_dtype: torch.dtype | None = None,
        **kwargs: Any,
    ) -> TemperatureFit:
        """Run ``model`` over ``task``'s calibration demos, fit the temperature and store it.

        Args:
            task: the task name.
            model: TensorDict module writing ``("logits", head)`` for this scaler's heads.
            demos: TensorDicts with the model inputs and ``("target", head)`` labels.
            device, dtype, translation_dtype: see
                :func:`~uatorchrl.modules.temperature_fit.collect_logits`.
            **kwargs: passed to :func:`~uatorchrl.modules.temperature_fit.fit_temperature`.

        Returns:
            The :class:`~uatorchrl.modules.temperature_fit.TemperatureFit`.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from tensordict.nn import TensorDictModule
            >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
            <torch._C.Generator object at ...>
            >>> net = torch.nn.Linear(3, 2)
            >>> with torch.no_grad():  # logits = +-3 * obs[:, 0]
            ...     _ = net.weight.copy_(torch.tensor([[3.0, 0, 0], [-3.0, 0, 0]])), net.bias.zero_()
            >>> model = TensorDictModule(net, in_keys=["obs"], out_keys=[("logits", "collision")])
            >>> obs = torch.randn(4000, 3)
            >>> y = torch.distributions.Categorical(logits=net(obs).detach() / 2.0).sample()  # T0 = 2
            >>> demos = [TensorDict(obs=o, target=TensorDict(collision=t, batch_size=[1000]), batch_size=[1000])
            ...          for o, t in zip(obs.split(1000), y.split(1000))]
            >>> scaler = TemperatureScaler(heads=["collision"])
            >>> report = scaler.fit_model("push", model, demos)
            >>> scaler.tasks, report.n_samples, report.converged, round(scaler.temperature("push"))
            (('push',), 4000, True, 2)
        """
        from uatorchrl.modules.temperature_fit import collect_logits

        cache = collect_logits(
            model,
            demos,
            self.heads,
            device=device,
            dtype=dtype,
            translation_dtype=translation_dtype,
        )
        return self.fit(task, cache.logits, cache.target, **kwargs)

    # -----------------------------------------------------------------------------------------
    # Forward
    # -----------------------------------------------------------------------------------------

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write ``("scaled_logits", head) = logits / T[task]`` for every head (see the class doc)."""
        names, batch = read_task_names(tensordict, self.task_key)
        temps = self._lookup(names)  # [n, n_cols] float64
        single = len(set(names)) == 1
        for col, (head, ik, ok) in enumerate(
            zip(self.heads, self._logits_keys, self._scaled_keys, strict=True)
        ):
            z = tensordict.get(ik, None)
            if z is None:
                raise KeyError(
                    f"no {head} logits under {ik!r}; the policy must write them there, or "
                    f"construct the scaler with heads=[...] / in_keys=[...] that it does write"
                )
            t = temps[:, col if self.per_head else 0]
            if single:
                t = t[0]
            else:
                if tuple(z.shape[: len(batch)]) != tuple(batch):
                    raise ValueError(
                        f"{head} logits {tuple(z.shape)} do not start with the batch shape "
                        f"{tuple(batch)} of the task names"
                    )
                t = t.reshape(*batch, *([1] * (z.dim() - len(batch))))
            tensordict.set(ok, z / t.to(device=z.device, dtype=z.dtype))
        if self.temperature_key is not None:
            shape = tuple(tensordict.batch_size)
            out = temps if self.per_head else temps[:, 0]
            if single and math.prod(shape) != len(names):
                out = out[:1].expand(math.prod(shape), *out.shape[1:])
            tensordict.set(self.temperature_key, out.reshape(shape + tuple(out.shape[1:])))
        return tensordict

    def _lookup(self, names: Sequence[str]) -> torch.Tensor:
        buf = self.log_temperature
        unknown = sorted({n for n in names if n not in self._task_index})
        for n in unknown:
            if self.strict:
                raise KeyError(
                    f"task {n!r} has no temperature (known tasks: {list(self._task_names)}); "
                    "fit it with TemperatureScaler.fit()/fit_model(), or set it with "
                    "set_temperature(); pass strict=False to use T = 1"
                )
            if n not in self._warned:
                self._warned.add(n)
                warnings.warn(
                    f"task {n!r} has no fitted temperature; using T = 1 (uncalibrated). Fit it "
                    "on the task's calibration demos with TemperatureScaler.fit_model(task, "
                    "model, demos) or set it with set_temperature()",
                    UserWarning,
                    stacklevel=3,
                )
        # Unknown tasks index an extra row of log T = 0 (T = 1).
        table = torch.cat([buf, torch.zeros(1, buf.shape[1], dtype=buf.dtype, device=buf.device)])
        idx = torch.tensor(
            [self._task_index.get(n, len(self._task_names)) for n in names], device=buf.device
        )
        return table[idx].exp()

    # -----------------------------------------------------------------------------------------
    # State
    # -----------------------------------------------------------------------------------------

    def get_extra_state(self) -> dict[str, Any]:
        """Task names, heads, mode and fit reports (the temperatures live in the buffer)."""
        return {
            "version": FILE_VERSION,
            "heads": list(self.heads),
            "per_head": self.per_head,
            "tasks": list(self._task_names),
            "fits": self.fits,
        }

    def set_extra_state(self, state: Any) -> None:
        """Restore what :meth:`get_extra_state` saved (called by ``load_state_dict``)."""
        tasks = self._check_state(state, self.log_temperature.shape[0])
        self._task_names = tasks
        self._task_index = {t: i for i, t in enumerate(tasks)}
        self._fits = {k: dict(v) for k, v in dict(state.get("fits", {})).items()}
        self._warned = set()

    def _check_state(self, state: Any, n_rows: int | None) -> list[str]:
        """Validate an extra state (and the number of temperature rows); return its task names."""
        if not isinstance(state, Mapping) or "tasks" not in state:
            raise ValueError(f"not a TemperatureScaler extra state: {state!r}")
        if (
            list(state.get("heads", [])) != list(self.heads)
            or bool(state.get("per_head")) != self.per_head
        ):
            raise ValueError(
                f"state_dict is for heads={state.get('heads')} per_head={state.get('per_head')}, "
                f"this scaler has heads={list(self.heads)} per_head={self.per_head}; construct "
                "a matching TemperatureScaler before loading"
            )
        tasks = [str(t) for t in state["tasks"]]
        if n_rows is not None and len(tasks) != n_rows:
            raise ValueError(
                f"state_dict names {len(tasks)} tasks but holds {n_rows} temperature rows"
            )
        return tasks

    def _load_from_state_dict(
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ):
        # The number of tasks is data, not architecture: resize the buffer to the incoming one
        # so that loading into a fresh scaler (0 tasks) works. Validate first, so that a
        # mismatched state_dict leaves this scaler untouched.
        key = prefix + "log_temperature"
        extra = state_dict.get(prefix + "_extra_state")
        incoming = state_dict.get(key)
        if incoming is not None and extra is not None:
            if incoming.dim() != 2 or incoming.shape[1] != self._n_cols:
                raise ValueError(
                    f"state_dict {key!r} has shape {tuple(incoming.shape)}, expected "
                    f"[n_tasks, {self._n_cols}] for heads={list(self.heads)} "
                    f"per_head={self.per_head}; construct a matching TemperatureScaler"
                )
            self._check_state(extra, incoming.shape[0])
            self.log_temperature = torch.empty(
                incoming.shape, dtype=self.log_temperature.dtype, device=self.log_temperature.device
            )
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the temperatures (and fit reports) as a small JSON file.

        Format: ``{"format": "uatorchrl-temperatures", "version": 1, "heads": [...],
        "per_head": bool, "temperatures": {task: T or {head: T}}, "fits": {task: {...}}}``.

        Returns:
            The path written.

        Examples:
            >>> import tempfile, os
            >>> scaler = TemperatureScaler(temperatures={"push": 2.5})
            >>> with tempfile.TemporaryDirectory() as d:
            ...     path = scaler.save(os.path.join(d, "t.json"))
            ...     round(TemperatureScaler.load(path).temperature("push"), 12)
            2.5
        """
        path = Path(path)
        doc = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "heads": list(self.heads),
            "per_head": self.per_head,
            "temperatures": {t: self.temperature(t) for t in self._task_names},
            "fits": self.fits,
        }
        path.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, **kwargs: Any) -> TemperatureScaler:
        """Read a file written by :meth:`save`.

        Args:
            path: the JSON file.
            **kwargs: other constructor arguments (``strict``, ``in_keys``, ...).

        Raises:
            ValueError: not JSON, wrong ``format`` tag or version, unknown heads, a bad
                ``per_head`` flag, or a missing / non-positive temperature (the message names
                the file and the entry).

        Examples:
            >>> import tempfile, os
            >>> with tempfile.TemporaryDirectory() as d:
            ...     p = os.path.join(d, "t.json")
            ...     _ = open(p, "w").write('{"format": "something-else"}')
            ...     TemperatureScaler.load(p)
            Traceback (most recent call last):
            ...
            ValueError: ...t.json is not a temperature file: format is 'something-else', expected 'uatorchrl-temperatures'
        """
        path = Path(path)
        doc = read_format_file(path, FILE_FORMAT, FILE_VERSION, "temperature file")
        heads = doc.get("heads")
        if not isinstance(heads, list) or not heads or not all(isinstance(h, str) for h in heads):
            raise ValueError(
                f"{path}: 'heads' must be a non-empty list of head names, got {heads!r}"
            )
        for h in heads:
            try:
                check_head(h)
            except ValueError as err:
                raise ValueError(f"{path}: {err}") from None
        per_head = doc.get("per_head")
        if not isinstance(per_head, bool):
            raise ValueError(f"{path}: 'per_head' must be true or false, got {per_head!r}")
        temps = doc.get("temperatures")
        if not isinstance(temps, dict):
            raise ValueError(f"{path}: 'temperatures' must be an object task -> T, got {temps!r}")
        fits = doc.get("fits", {})
        if not isinstance(fits, dict):
            raise ValueError(f"{path}: 'fits' must be an object task -> report, got {fits!r}")
        scaler = cls(heads=heads, per_head=per_head, **kwargs)
        for task, t in temps.items():
            try:
                scaler.set_temperature(task, t)
            except ValueError as err:
                raise ValueError(f"{path}: {err}") from None
        for task, report in fits.items():
            if task not in scaler._task_index or not isinstance(report, dict):
                raise ValueError(
                    f"{path}: fit report for {task!r} has no temperature or is not an object"
                )
            scaler._fits[task] = dict(report)
        return scaler

    def extra_repr(self) -> str:
        return f"heads={list(self.heads)}, per_head={self.per_head}, strict={self.strict}, tasks={list(self._task_names)}"


def _check_t(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if isinstance(value, torch.Tensor) and value.numel() == 1 and value.is_floating_point():
            value = float(value)
        else:
            raise ValueError(f"{what} must be a finite number > 0, got {value!r}")
    t = float(value)
    if not (0.0 < t < math.inf):
        raise ValueError(f"{what} must be a finite number > 0, got {value!r}")
    return t


def _flatten_names(raw: Any) -> tuple[list[Any], tuple[int, ...]]:
    """Nested lists -> (flat list, shape); shape () for a leaf."""
    if not isinstance(raw, (list, tuple)):
        return [raw], ()
    if not raw:
        return [], (0,)
    parts = [_flatten_names(r) for r in raw]
    shapes = {s for _, s in parts}
    if len(shapes) != 1:
        return [], (-1,)
    return [n for names, _ in parts for n in names], (len(raw), *shapes.pop())


def _describe(raw: Any) -> str:
    if isinstance(raw, (list, tuple)):
        return f"a {type(raw).__name__} of {len(raw)} ({raw[:3]!r}...)"
    if isinstance(raw, torch.Tensor):
        return f"a tensor of shape {tuple(raw.shape)}"
    return repr(raw)


def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, bool):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    return v
