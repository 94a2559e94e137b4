"""Snapshot-ensemble disagreement: what other versions of the policy say about the same scene.

One softmax heatmap measures its own spread (aleatoric: the expert's demos disagree there), not
whether the model knows the scene. Snapshots of the same training run (25 %, 50 %, 100 % of its
steps) that agree on a scene have learnt it the same way; where they disagree, the deployed
model's answer is one of several a little more or less training would have given. This module
runs the other members (any actors reading the deployed actor's inputs, e.g. its training
snapshots from :func:`uatorchrl.checkpoint.load_actor`) on the observation the deployed actor
just read, and writes, per sample, under ``("signals", "ensemble", ...)``:

* ``"argmax_spread_cm"`` — the root-mean-square distance of the K + 1 translation argmax voxels
  (the deployed actor's and every member's) from their mean, in cm (the voxel size from the
  scene bounds, as :class:`~uatorchrl.modules.signals.UncertaintySignals` computes it);
* ``"js_translation"`` — the mean over the K + 1 models' pairs of the Jensen-Shannon divergence
  (nats, in ``[0, ln 2]``) of their translation distributions;
* ``"rotation_agreement"``, ``"gripper_agreement"`` — the share of members whose argmax equals
  the deployed actor's (rotation: all three euler axes).

All from raw logits (the members have no temperatures of their own). Identical members give
0, 0, 1 and 1. Cost: one forward pass of every member per keyframe (the ten-task checkpoint's
two snapshots: 0.58 s per keyframe against 0.28 s for the deployed forward, one torch thread
on a 2-core x86-64 VM with another job on both cores), so it is not in the default policy.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from uatorchrl.modules import VoxelActor, VoxelActorConfig
    >>> cfg = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16,
    ...                        depth=1, heads=2)
    >>> deployed = VoxelActor(cfg)
    >>> td = TensorDict({"voxel_grid": torch.rand(1, 10, 8, 8, 8),
    ...                  ("observation", "proprio"): torch.rand(1, 4),
    ...                  ("observation", "scene_bounds"): torch.tensor([[0.0, 0, 0, 0.8, 0.8, 0.8]])},
    ...                 batch_size=[1])
    >>> td["language_instruction"] = "push the cube"
    >>> td = deployed(td)
    >>> out = EnsembleSignals([deployed])(td)  # a member identical to the deployed actor
    >>> sig = out["signals", "ensemble"]
    >>> float(sig["argmax_spread_cm"]), round(float(sig["js_translation"]), 9)
    (0.0, 0.0)
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from uatorchrl.heads import LOGITS_KEY

__all__ = ["ENSEMBLE_KEY", "EnsembleSignals", "js_divergence"]

ENSEMBLE_KEY = ("signals", "ensemble")


def js_divergence(logits_p: torch.Tensor, logits_q: torch.Tensor, event_dims: int) -> torch.Tensor:
    """Jensen-Shannon divergence (nats) between the categoricals of two logit tensors.

    ``JS(P, Q) = KL(P || M) / 2 + KL(Q || M) / 2`` with ``M = (P + Q) / 2``, over the last
    ``event_dims`` dims, in float64 (terms with ``p = 0`` contribute 0).

    Examples:
        >>> import math
        >>> js = js_divergence(torch.tensor([[10.0, -10.0]]), torch.tensor([[-10.0, 10.0]]), 1)
        >>> round(float(js), 6) == round(math.log(2), 6)  # disjoint supports: ln 2
        True
    """
    lp = torch.log_softmax(logits_p.double().flatten(-event_dims), -1)
    lq = torch.log_softmax(logits_q.double().flatten(-event_dims), -1)
    # log M; where P and Q agree exactly it is theirs (so identical members give exactly 0)
    lm = torch.logaddexp(lp, lq) - torch.log(torch.tensor(2.0, dtype=torch.float64))
    lm = torch.where(lp == lq, lp, lm)
    p, q = lp.exp(), lq.exp()
    kl_pm = torch.where(p > 0, p * (lp - lm), torch.zeros_like(p)).sum(-1)
    kl_qm = torch.where(q > 0, q * (lq - lm), torch.zeros_like(q)).sum(-1)
    return 0.5 * (kl_pm + kl_qm)


def _argmax_voxel(logits: torch.Tensor) -> torch.Tensor:
    """``[*B, X, Y, Z]`` -> ``[*B, 3]`` the first maximal voxel (C order), float64."""
    shape = logits.shape[-3:]
    flat = logits.flatten(-3).argmax(-1)
    x = flat // (shape[1] * shape[2])
    y = (flat // shape[2]) % shape[1]
    z = flat % shape[2]
    return torch.stack([x, y, z], -1).double()


class EnsembleSignals(TensorDictModuleBase):
    """Writes the snapshot-ensemble disagreement signals (see the module docstring).

    Args:
        members: the other actors (``nn.Module`` TensorDict modules writing
            ``("logits", head)``); put in eval mode here.
        logits_key: where the deployed actor wrote its raw logits.
        bounds_key: the scene bounds in metres ``[*B, 6]`` (for centimetres).

    Raises:
        ValueError: no member.
    """

    def __init__(
        self,
        members: Sequence[nn.Module],
        *,
        logits_key: NestedKey = LOGITS_KEY,
        bounds_key: NestedKey = ("observation", "scene_bounds"),
    ) -> None:
        super().__init__()
        if not members:
            raise ValueError("EnsembleSignals needs at least one member besides the deployed actor")
        self.members = nn.ModuleList(members).eval()
        self.raw = (logits_key,) if isinstance(logits_key, str) else tuple(logits_key)
        self.bounds_key = (bounds_key,) if isinstance(bounds_key, str) else tuple(bounds_key)
        reads = {k for m in self.members for k in getattr(m, "in_keys", [])}
        self.in_keys = sorted(reads, key=str) + [
            self.raw + (h,) for h in ("translation", "rotation", "gripper")
        ]
        self.in_keys.append(self.bounds_key)
        names = ("argmax_spread_cm", "js_translation", "rotation_agreement", "gripper_agreement")
        self.out_keys = [(*ENSEMBLE_KEY, n) for n in names]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        own = {h: tensordict.get(self.raw + (h,)) for h in ("translation", "rotation", "gripper")}
        outs = []
        for m in self.members:
            # a scratch view: the member's logits must not overwrite the deployed actor's
            td = tensordict.select(*getattr(m, "in_keys", []), strict=False).clone(False)
            td = m(td)
            outs.append({h: td.get((LOGITS_KEY, h)) for h in own})
        models = [own, *outs]
        voxels = torch.stack([_argmax_voxel(o["translation"]) for o in models], 0)  # [K+1,*B,3]
        centre = voxels.mean(0, keepdim=True)
        spread = ((voxels - centre) ** 2).sum(-1).mean(0).sqrt()
        bounds = tensordict.get(self.bounds_key).double()
        grid = torch.tensor(own["translation"].shape[-3:], dtype=torch.float64)
        voxel_cm = (100.0 * (bounds[..., 3:] - bounds[..., :3]) / grid).mean(-1)
        pairs = [(i, j) for i in range(len(models)) for j in range(i + 1, len(models))]
        js = torch.stack(
            [js_divergence(models[i]["translation"], models[j]["translation"], 3) for i, j in pairs]
        ).mean(0)
        rot0 = own["rotation"].argmax(-1)
        grip0 = own["gripper"].argmax(-1)
        rot_agree = torch.stack([(o["rotation"].argmax(-1) == rot0).all(-1) for o in outs]).double()
        grip_agree = torch.stack([o["gripper"].argmax(-1) == grip0 for o in outs]).double()
        tensordict.set((*ENSEMBLE_KEY, "argmax_spread_cm"), (spread * voxel_cm).float())
        tensordict.set((*ENSEMBLE_KEY, "js_translation"), js.float())
        tensordict.set((*ENSEMBLE_KEY, "rotation_agreement"), rot_agree.mean(0).float())
        tensordict.set((*ENSEMBLE_KEY, "gripper_agreement"), grip_agree.mean(0).float())
        return tensordict
