"""Per-keyframe uncertainty signals of the deployed policy, for the keyframe log.

The selector decides; this module only measures what the heatmaps said when it did, so that
later analyses (where does uncertainty-aware selection help, can a failure be predicted) run on
logged episodes instead of new ones. It runs after the selector and writes, per sample:

* ``("signals", "moved_voxels")`` — Euclidean distance between the chosen and the argmax voxel,
  in voxels; ``("signals", "moved_cm")`` the same in centimetres (the voxel size from the scene
  bounds, ``100 * (hi - lo) / V``, mean over axes);
* ``("signals", "max_prob")``, ``("signals", "entropy")`` — the translation heatmap's largest
  probability and its entropy (nats), from the raw logits;
* ``("signals", "confidence", head)`` — each head's probability of its argmax action (the
  rotation head: the product over its three euler axes, which are independent categoricals);
* with ``shape=True``, the heatmaps' shape beyond the max: the translation heatmap's modes
  (:func:`heatmap_modes`: how many, the two heaviest one's mass, the second's peak against the
  first's and their distance in cm) and each discrete head's entropy and margin
  (:func:`head_shape`);
* max_prob, entropy and the confidences from ``("scaled_logits", ...)`` under
  ``("signals", "calibrated", ...)``, when a
  :class:`~uatorchrl.modules.temperature.TemperatureScaler` ran (``NaN`` otherwise), so a
  greedy episode logs the calibrated view too when a scaler is given;
* with distractors in the scene (the keyframe env then labels its cloud's points,
  ``("observation", "point_cloud", "label")``: 1 task object, 2 distractor), for the argmax and
  the chosen voxel: the distance in cm from the voxel's centre to the nearest distractor point
  and to the nearest task-object point (``NaN`` if the cloud shows none), and
  ``..._on_distractor`` (1.0 or 0.0): the voxel is within one voxel diagonal of a distractor
  point and nearer to a distractor than to any task object -- ``("signals", "argmax_on_distractor")``
  says how often the pre-trained argmax locked onto the wrong object.

Probabilities are :func:`~uatorchrl.modules.selector.probabilities` (float32 softmax, as the
selector sees them); entropy is ``-sum p log p`` from ``log_softmax`` in float32.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> td = TensorDict({
    ...     "logits": {"translation": torch.zeros(1, 4, 4, 4), "rotation": torch.zeros(1, 3, 8),
    ...                "gripper": torch.tensor([[0.0, 0.0]]), "collision": torch.zeros(1, 2)},
    ...     "action_index": {"translation": torch.tensor([[0, 0, 2]]),
    ...                      "greedy_translation": torch.tensor([[0, 0, 0]])},
    ...     "observation": {"scene_bounds": torch.tensor([[0.0, 0, 0, 0.4, 0.4, 0.4]])},
    ... }, batch_size=[1])
    >>> out = UncertaintySignals()(td)
    >>> round(float(out["signals", "moved_cm"]), 3), round(float(out["signals", "max_prob"]), 4)
    (20.0, 0.0156)
    >>> round(float(out["signals", "entropy"]), 4), float(out["signals", "confidence", "gripper"])
    (4.1589, 0.5)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from uatorchrl.heads import HEADS, LOGITS_KEY, SCALED_LOGITS_KEY
from uatorchrl.modules.selector import probabilities

__all__ = [
    "LABEL_KEY",
    "SIGNALS_KEY",
    "UncertaintySignals",
    "distractor_signals",
    "head_shape",
    "heatmap_modes",
]

SIGNALS_KEY = "signals"
LABEL_KEY = ("observation", "point_cloud", "label")
"""Per-point labels of a cloud with distractors (the keyframe env's ``LABEL_TASK`` = 1,
``LABEL_DISTRACTOR`` = 2)."""
_TASK, _DISTRACTOR = 1, 2


def distractor_signals(
    voxel: torch.Tensor, xyz: torch.Tensor, label: torch.Tensor, bounds: torch.Tensor, grid: int
) -> dict[str, torch.Tensor]:
    """Distances (cm) from a voxel's centre to the nearest distractor and task-object point.

    Args:
        voxel: ``[*B, 3]`` voxel indices; xyz: ``[*B, N, 3]`` points (m); label: ``[*B, N]``;
        bounds: ``[*B, 6]`` scene bounds (m); grid: voxels per axis.

    Returns:
        ``{"distractor_cm", "task_cm", "on_distractor"}``, each ``[*B]`` float32 (``NaN``:
        no such point in the cloud; ``on_distractor`` 1.0 when the distractor is within one
        voxel diagonal and nearer than every task object).

    Examples:
        >>> xyz = torch.tensor([[[0.05, 0.05, 0.05], [0.35, 0.35, 0.05]]])
        >>> label = torch.tensor([[2, 1]], dtype=torch.uint8)
        >>> out = distractor_signals(torch.tensor([[0, 0, 0]]), xyz, label,
        ...                          torch.tensor([[0.0, 0, 0, 0.4, 0.4, 0.4]]), grid=4)
        >>> round(float(out["distractor_cm"]), 2), float(out["on_distractor"])  # centre 5 cm
        (0.0, 1.0)
    """
    bounds = bounds.double()
    lo, hi = bounds[..., :3], bounds[..., 3:]
    size = (hi - lo) / grid
    centre = lo + (voxel.double() + 0.5) * size
    dist = (xyz.double() - centre.unsqueeze(-2)).norm(dim=-1) * 100.0
    nan = torch.tensor(float("nan"), dtype=torch.float64)

    def nearest(which: int) -> torch.Tensor:
        d = torch.where(label == which, dist, torch.tensor(float("inf"), dtype=torch.float64))
        d = d.amin(-1)
        return torch.where(torch.isinf(d), nan, d)

    d_dis, d_task = nearest(_DISTRACTOR), nearest(_TASK)
    reach = 100.0 * size.norm(dim=-1)  # one voxel diagonal, cm
    on = (d_dis <= reach) & ~(d_task <= d_dis)  # a NaN task distance: no task object seen
    return {
        "distractor_cm": d_dis.float(),
        "task_cm": d_task.float(),
        "on_distractor": on.float(),
    }


_STRUCTURE_RANK = {6: 1, 18: 2, 26: 3}  # connectivity -> ndimage.generate_binary_structure rank


def heatmap_modes(
    logits: torch.Tensor, threshold: float = 0.1, connectivity: int = 26
) -> dict[str, torch.Tensor]:
    """The translation heatmap's modes: the connected regions of ``p >= threshold * max p``.

    A second region far from the first is what one heatmap can say about a scene the policy
    reads two ways (two cubes, the tool or the cube); its mass says how much the policy
    believes the other reading. Regions are ranked by probability mass (the heaviest first, as
    the ``"region"`` selector ranks them); a region's peak is its most probable voxel.

    Args:
        logits: ``[*B, X, Y, Z]`` translation logits (raw or temperature-scaled).
        threshold: the fraction of the peak probability a voxel needs to belong to a mode.
        connectivity: voxels are neighbours if they share a face (6), an edge (18) or a
            corner (26).

    Returns:
        ``[*B]`` float32 each: ``"n_modes"`` (the number of regions), ``"first_mass"`` and
        ``"second_mass"`` (the two heaviest regions' probability mass; 0 without a second),
        ``"second_ratio"`` (the second region's peak probability over the grid's; 0 without
        one) and ``"second_voxels"`` (Euclidean distance between the two regions' peaks, in
        voxels; ``NaN`` without a second).

    Examples:
        >>> logits = torch.full((1, 5, 5, 5), -20.0)
        >>> logits[0, 0, 0, 0], logits[0, 4, 4, 4] = 2.0, 1.0
        >>> out = heatmap_modes(logits)
        >>> int(out["n_modes"]), round(float(out["second_ratio"]), 4)
        (2, 0.3679)
        >>> round(float(out["second_voxels"]), 3)  # corner to corner: 4 * sqrt(3)
        6.928
    """
    if not 0 < threshold <= 1:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    if connectivity not in _STRUCTURE_RANK:
        raise ValueError(f"connectivity must be 6, 18 or 26, got {connectivity}")
    from scipy import ndimage  # noqa: PLC0415

    batch = logits.shape[:-3]
    grids = logits.reshape(-1, *logits.shape[-3:])
    structure = ndimage.generate_binary_structure(3, _STRUCTURE_RANK[connectivity])
    names = ("n_modes", "first_mass", "second_mass", "second_ratio", "second_voxels")
    out = {k: torch.empty(grids.shape[0], dtype=torch.float64) for k in names}
    for i, g in enumerate(grids):
        x = g.double().reshape(-1)
        # the selector's test (float64 logits): p >= threshold * max p
        mask = (x - x.max()) >= math.log(threshold)
        labels_np, n = ndimage.label(mask.reshape(g.shape).numpy(), structure=structure)
        fg = mask.nonzero().squeeze(-1)  # the voxels above the threshold, ascending
        fg_labels = torch.from_numpy(labels_np.reshape(-1)[fg.numpy()].astype("int64")) - 1
        p_fg = probabilities(g).reshape(-1)[fg].double()
        mass = torch.zeros(n, dtype=torch.float64).index_add_(0, fg_labels, p_fg)
        peak_p = torch.zeros(n, dtype=torch.float64).scatter_reduce_(
            0, fg_labels, p_fg, reduce="amax"
        )
        order = torch.argsort(mass, descending=True, stable=True)
        out["n_modes"][i] = n
        out["first_mass"][i] = mass[order[0]]
        if n < 2:
            out["second_mass"][i] = out["second_ratio"][i] = 0.0
            out["second_voxels"][i] = float("nan")
            continue
        a, b = int(order[0]), int(order[1])
        out["second_mass"][i] = mass[b]
        out["second_ratio"][i] = peak_p[b] / peak_p.max()
        peaks = []
        for lab in (a, b):  # the region's most probable voxel (the first in C order if tied)
            member = (fg_labels == lab).nonzero().squeeze(-1)
            idx = int(fg[member[p_fg[member].argmax()]])
            peaks.append(torch.tensor(np.unravel_index(idx, g.shape), dtype=torch.float64))
        out["second_voxels"][i] = (peaks[0] - peaks[1]).norm()
    return {k: v.reshape(batch).float() for k, v in out.items()}


def head_shape(head: str, logits: torch.Tensor) -> dict[str, torch.Tensor]:
    """Entropy (nats) and margin (top probability minus the second) of a discrete head.

    The rotation head is three independent categoricals (euler axes): its entropy is their sum,
    its margin the smallest of the three. Gripper and collision heads are one categorical each.

    Examples:
        >>> out = head_shape("gripper", torch.tensor([[0.0, 0.0]]))
        >>> round(float(out["entropy"]), 4), float(out["margin"])
        (0.6931, 0.0)
    """
    logp = torch.log_softmax(logits.float(), -1)
    entropy = -(logp.exp() * logp).sum(-1)
    top2 = logp.exp().topk(2, dim=-1).values
    margin = top2[..., 0] - top2[..., 1]
    if head == "rotation":
        return {"entropy": entropy.sum(-1), "margin": margin.amin(-1)}
    return {"entropy": entropy, "margin": margin}


def _translation_stats(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    p = probabilities(logits)
    flat = logits.reshape(*logits.shape[:-3], -1).float()
    logp = torch.log_softmax(flat, -1)
    entropy = -(logp.exp() * logp).sum(-1)
    return p.reshape(*p.shape[:-3], -1).amax(-1), entropy


def _confidence(head: str, logits: torch.Tensor) -> torch.Tensor:
    if head == "translation":
        return probabilities(logits).reshape(*logits.shape[:-3], -1).amax(-1)
    conf = torch.softmax(logits.float(), -1).amax(-1)
    return conf.prod(-1) if head == "rotation" else conf


class UncertaintySignals(TensorDictModuleBase):
    """Writes the per-keyframe uncertainty signals (see the module docstring).

    Args:
        heads: the heads whose confidence is logged.
        logits_key, scaled_logits_key: where the raw and the temperature-scaled logits live.
        bounds_key: the scene bounds in metres ``[*B, 6]`` (for ``moved_cm``).
        shape: also log the heatmaps' shape beyond the max, from the raw logits (off by
            default: on a 100^3 grid it costs ~0.1 s per keyframe, about twice the softmax, on
            a 2-core x86-64 VM under load): :func:`heatmap_modes` of the translation head as ``("signals", "n_modes")``,
            ``"first_mass"``, ``"second_mass"``, ``"second_ratio"`` and ``"second_cm"`` (the
            peaks' distance in cm), and :func:`head_shape` of every other head as
            ``("signals", "head_entropy", head)`` and ``("signals", "margin", head)``.
        mode_threshold, mode_connectivity: :func:`heatmap_modes`' ``threshold`` and
            ``connectivity``.

    Examples:
        >>> sig = UncertaintySignals()
        >>> sig.out_keys[:3]
        [('signals', 'moved_voxels'), ('signals', 'moved_cm'), ('signals', 'max_prob')]
    """

    def __init__(
        self,
        heads: tuple[str, ...] = HEADS,
        *,
        logits_key: NestedKey = LOGITS_KEY,
        scaled_logits_key: NestedKey = SCALED_LOGITS_KEY,
        bounds_key: NestedKey = ("observation", "scene_bounds"),
        shape: bool = False,
        mode_threshold: float = 0.1,
        mode_connectivity: int = 26,
    ) -> None:
        super().__init__()
        self.heads = tuple(heads)
        self.shape = bool(shape)
        self.mode_threshold, self.mode_connectivity = float(mode_threshold), int(mode_connectivity)
        if self.shape:  # bad values fail here, not at the first keyframe
            heatmap_modes(torch.zeros(1, 1, 1), self.mode_threshold, self.mode_connectivity)
        self.raw = (logits_key,) if isinstance(logits_key, str) else tuple(logits_key)
        self.scaled = (
            (scaled_logits_key,) if isinstance(scaled_logits_key, str) else tuple(scaled_logits_key)
        )
        self.bounds_key = (bounds_key,) if isinstance(bounds_key, str) else tuple(bounds_key)
        # scaled logits are optional inputs: read with a default, so they are not in_keys
        self.in_keys = [
            *(self.raw + (h,) for h in self.heads),
            ("action_index", "translation"),
            ("action_index", "greedy_translation"),
            self.bounds_key,
        ]
        names = ["moved_voxels", "moved_cm", "max_prob", "entropy"]
        self.out_keys = (
            [(SIGNALS_KEY, n) for n in names]
            + [(SIGNALS_KEY, "confidence", h) for h in self.heads]
            + [(SIGNALS_KEY, "calibrated", n) for n in ("max_prob", "entropy")]
            + [(SIGNALS_KEY, "calibrated", "confidence", h) for h in self.heads]
        )
        if self.shape:
            others = [h for h in self.heads if h != "translation"]
            self.out_keys += (
                [(SIGNALS_KEY, n) for n in ("n_modes", "first_mass", "second_mass")]
                + [(SIGNALS_KEY, "second_ratio"), (SIGNALS_KEY, "second_cm")]
                + [(SIGNALS_KEY, "head_entropy", h) for h in others]
                + [(SIGNALS_KEY, "margin", h) for h in others]
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chosen = tensordict.get(("action_index", "translation")).double()
        greedy = tensordict.get(("action_index", "greedy_translation")).double()
        moved = (chosen - greedy).norm(dim=-1)
        raw_t = tensordict.get(self.raw + ("translation",))
        bounds = tensordict.get(self.bounds_key).double()
        grid = torch.tensor(raw_t.shape[-3:], dtype=torch.float64)
        voxel_cm = (100.0 * (bounds[..., 3:] - bounds[..., :3]) / grid).mean(-1)
        tensordict.set((SIGNALS_KEY, "moved_voxels"), moved.float())
        tensordict.set((SIGNALS_KEY, "moved_cm"), (moved * voxel_cm).float())
        for prefix, out in ((self.raw, ()), (self.scaled, ("calibrated",))):
            t = tensordict.get(prefix + ("translation",), None)
            if t is None:
                nan = torch.full(moved.shape, float("nan"))
                max_p = entropy = nan
                conf = {h: nan for h in self.heads}
            else:
                max_p, entropy = _translation_stats(t)
                conf = {"translation": max_p}  # the same number: not computed twice
                for h in self.heads:
                    if h == "translation":
                        continue
                    x = tensordict.get(prefix + (h,), None)  # a scaler may scale some heads only
                    conf[h] = (
                        torch.full(moved.shape, float("nan")) if x is None else _confidence(h, x)
                    )
            tensordict.set((SIGNALS_KEY, *out, "max_prob"), max_p)
            tensordict.set((SIGNALS_KEY, *out, "entropy"), entropy)
            for h in self.heads:
                tensordict.set((SIGNALS_KEY, *out, "confidence", h), conf[h])
        if self.shape:
            modes = heatmap_modes(raw_t, self.mode_threshold, self.mode_connectivity)
            for k in ("n_modes", "first_mass", "second_mass", "second_ratio"):
                tensordict.set((SIGNALS_KEY, k), modes[k])
            tensordict.set((SIGNALS_KEY, "second_cm"), (modes["second_voxels"] * voxel_cm).float())
            for h in self.heads:
                if h != "translation":
                    hs = head_shape(h, tensordict.get(self.raw + (h,)))
                    tensordict.set((SIGNALS_KEY, "head_entropy", h), hs["entropy"])
                    tensordict.set((SIGNALS_KEY, "margin", h), hs["margin"])
        label = tensordict.get(LABEL_KEY, None)  # only a cloud with distractors has labels
        if label is not None:
            xyz = tensordict.get(("observation", "point_cloud", "xyz"))
            for name, voxel in (("argmax", greedy), ("chosen", chosen)):
                sig = distractor_signals(voxel, xyz, label, bounds, int(raw_t.shape[-1]))
                for k, v in sig.items():
                    tensordict.set((SIGNALS_KEY, f"{name}_{k}"), v)
        return tensordict
