"""Test-time augmentation: does the policy give the same answer for the scene moved a little?

The voxel actor was trained on PerAct's SE(3) augmentation (a yaw about the scene box's centre
and a shift, :func:`~uatorchrl.data.augmentation.se3_augment`), so for a scene it has learnt, the
same scene yawed and shifted by those magnitudes should give the same target, moved with it.
This module draws K such perturbations of the observation's point cloud (the same K at every
call, from ``seed``: a keyframe's signals do not depend on what ran before), voxelizes each,
runs the actor on it, maps the answers back to the original frame and writes, per sample, under
``("signals", "tta", ...)``:

* ``"spread_cm"`` — the root-mean-square distance (cm) of the K translation argmax points, mapped
  back, from the deployed argmax voxel's centre;
* ``"js_translation"`` — the mean over the K draws of the Jensen-Shannon divergence (nats)
  between the deployed translation heatmap and the draw's heatmap mapped back (each perturbed
  voxel's probability goes to the original voxel holding its centre; mass mapped outside the
  box is dropped and the rest renormalised);
* ``"gripper_agreement"`` — the share of draws whose gripper argmax equals the deployed one.

A draw keeps the deployed target inside the scene box (the augmentation's own rule, with the
argmax voxel's centre as the target). A draw of yaw 0 and shift 0 is the identity exactly, so
with zero magnitudes every signal is that of the plain forward: 0, 0 and 1. Cost: K voxelizations
and actor forwards per keyframe (the ten-task checkpoint, K = 4, a 32,768-point cloud: 1.25 s per
keyframe with one torch thread on a 2-core x86-64 VM with another job on both cores); it is not
in the default policy.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from uatorchrl.modules import VoxelActor, VoxelActorConfig, Voxelizer
    >>> cfg = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16,
    ...                        depth=1, heads=2)
    >>> vox, actor = Voxelizer(voxels=8), VoxelActor(cfg).eval()
    >>> td = TensorDict({"observation": {
    ...     "point_cloud": {"xyz": torch.rand(1, 300, 3), "valid": torch.ones(1, 300, dtype=torch.bool),
    ...                     "rgb": torch.randint(0, 255, (1, 300, 3), dtype=torch.uint8)},
    ...     "proprio": torch.rand(1, 4), "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]])}},
    ...     batch_size=[1])
    >>> td["language_instruction"] = "push the cube"
    >>> with torch.no_grad():
    ...     td = actor(vox(td))
    >>> same = TTASignals(vox, actor, draws=2, translation_fraction=0.0, max_yaw_deg=0.0)(td)
    >>> float(same["signals", "tta", "spread_cm"]), float(same["signals", "tta", "js_translation"])
    (0.0, 0.0)
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from uatorchrl.data.augmentation import se3_augment, yaw_matrix
from uatorchrl.heads import LOGITS_KEY
from uatorchrl.modules.ensemble_signals import js_divergence
from uatorchrl.modules.voxelizer import voxelize

__all__ = ["TTA_KEY", "TTASignals"]

TTA_KEY = ("signals", "tta")
_CLOUD = ("observation", "point_cloud")


def _voxel_centres(bounds: torch.Tensor, v: int) -> torch.Tensor:
    """``[V**3, 3]`` the centres of a grid's voxels in C order (float64)."""
    lo, hi = bounds[:3].double(), bounds[3:].double()
    ax = torch.arange(v, dtype=torch.float64) + 0.5
    idx = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    return lo + idx * (hi - lo) / v


class TTASignals(TensorDictModuleBase):
    """Writes the test-time-augmentation signals (see the module docstring).

    Args:
        voxelizer: the policy's :class:`~uatorchrl.modules.voxelizer.Voxelizer` (its grid size).
        actor: the deployed actor (run again on each perturbed grid).
        draws: K, the perturbations per keyframe.
        seed: the generator seed of the K draws (the same at every call).
        translation_fraction, max_yaw_deg, yaw_step_deg: the perturbation's magnitudes (the
            training augmentation's defaults).

    Raises:
        ValueError: ``draws < 1``.
    """

    def __init__(
        self,
        voxelizer: nn.Module,
        actor: nn.Module,
        *,
        draws: int = 4,
        seed: int = 0,
        translation_fraction: float = 0.125,
        max_yaw_deg: float = 45.0,
        yaw_step_deg: float = 5.0,
    ) -> None:
        super().__init__()
        if draws < 1:
            raise ValueError(f"draws must be >= 1, got {draws}")
        self.voxelizer, self.actor = voxelizer, actor
        self.draws, self.seed = int(draws), int(seed)
        self.magnitudes = {
            "translation_fraction": float(translation_fraction),
            "max_yaw_deg": float(max_yaw_deg),
            "yaw_step_deg": float(yaw_step_deg),
        }
        self._actor_inputs = [k for k in getattr(actor, "in_keys", []) if k != "voxel_grid"]
        self.in_keys = [
            *(_CLOUD + (k,) for k in ("xyz", "rgb", "valid")),
            ("observation", "scene_bounds"),
            *self._actor_inputs,
            (LOGITS_KEY, "translation"),
            (LOGITS_KEY, "gripper"),
        ]
        self.out_keys = [
            (*TTA_KEY, n) for n in ("spread_cm", "js_translation", "gripper_agreement")
        ]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch) else tensordict.unsqueeze(0)
        rows = [self._one(flat[i : i + 1]) for i in range(flat.shape[0])]
        for j, name in enumerate(("spread_cm", "js_translation", "gripper_agreement")):
            value = torch.tensor([r[j] for r in rows], dtype=torch.float32)
            tensordict.set((*TTA_KEY, name), value.reshape(batch))
        return tensordict

    def _one(self, td: TensorDictBase) -> tuple[float, float, float]:
        xyz, rgb, valid = (td.get(_CLOUD + (k,)) for k in ("xyz", "rgb", "valid"))
        bounds = td.get(("observation", "scene_bounds")).reshape(6)
        logits = td.get((LOGITS_KEY, "translation"))[0]
        v = int(logits.shape[-1])
        centres = _voxel_centres(bounds, v)
        a0 = centres[int(logits.flatten().argmax())]  # the deployed argmax voxel's centre
        target = torch.cat([a0.float(), torch.tensor([1.0, 0, 0, 0, 0, 0])])[None]
        g = torch.Generator().manual_seed(self.seed)
        lo, hi = bounds[:3].double(), bounds[3:].double()
        size = (hi - lo) / v
        centre = (lo + hi) / 2
        grip0 = int(td.get((LOGITS_KEY, "gripper"))[0].argmax())
        sq, js, agree = [], [], []
        for _ in range(self.draws):
            aug = se3_augment(xyz, valid, target, bounds, g, **self.magnitudes)
            yaw, shift = float(aug.yaw[0]), aug.shift[0].double()
            identity = yaw == 0.0 and not bool(shift.any())
            grid = voxelize(xyz if identity else aug.xyz, rgb, valid, bounds, v)
            # a new tensordict of the actor's other inputs: its logits must not land in the
            # deployed ones
            moved = td.select(*self._actor_inputs, strict=False)
            moved.set("voxel_grid", grid)
            out = self.actor(moved)
            lk = out.get((LOGITS_KEY, "translation"))[0]
            p = torch.softmax(lk.double().flatten(), 0)
            if identity:
                back, mapped = centres, p
            else:  # voxel centres of the moved frame, mapped back: R^T (q - c - shift) + c
                rot = yaw_matrix(torch.tensor(yaw, dtype=torch.float64))
                back = (centres - centre - shift) @ rot + centre
                idx = torch.floor((back - lo) / size).long()
                inside = ((idx >= 0) & (idx < v)).all(-1)
                flat_idx = (idx[:, 0] * v + idx[:, 1]) * v + idx[:, 2]
                mapped = torch.zeros(v**3, dtype=torch.float64).index_add_(
                    0, flat_idx[inside], p[inside]
                )
                mapped = mapped / mapped.sum() if mapped.sum() > 0 else mapped
            top = back[int(lk.flatten().argmax())]
            sq.append(float(((top - a0) ** 2).sum()))
            log_m = torch.log(mapped.clamp_min(1e-300)) if not identity else lk.double().flatten()
            js.append(float(js_divergence(logits.flatten()[None], log_m[None], 1)))
            agree.append(float(int(out.get((LOGITS_KEY, "gripper"))[0].argmax()) == grip0))
        return 100.0 * math.sqrt(sum(sq) / len(sq)), sum(js) / len(js), sum(agree) / len(agree)
