"""Discrete keyframe action <-> the env's continuous pose action (PerAct's discretisation).

* translation: voxel ``[i, j, k]`` of a ``V^3`` grid over the scene bounds <-> the voxel centre
  ``lo + (index + 0.5) * (hi - lo) / V``;
* rotation: euler angles (scipy's extrinsic ``"xyz"``, degrees, of the quaternion with
  ``w >= 0``) in bins of ``360 / R`` degrees: ``bin = round((angle + 180) / res) mod R``, decoded
  as ``bin * res - 180`` (PerAct's ``quaternion_to_discrete_euler`` and its inverse);
* gripper: 1 = open; collision: 1 = ignore collisions.

The env action layout is ``[x, y, z, qw, qx, qy, qz, gripper_open, ignore_collisions]``.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


def encode_action(
    action: torch.Tensor, bounds: torch.Tensor, voxels: int, rotation_bins: int = 72
) -> dict[str, torch.Tensor]:
    """Env actions ``[*B, 9]`` -> training labels per head (see :mod:`uatorchrl.heads`).

    Positions are clamped into the grid (a target on the far boundary maps to the last voxel).

    Examples:
        >>> a = torch.tensor([0.0, 0.0, 0.5, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
        >>> lab = encode_action(a, torch.tensor([-1.0, -1, 0, 1, 1, 1]), 100)
        >>> lab["translation"].tolist(), lab["rotation"].tolist(), int(lab["gripper"])
        ([50, 50, 50], [36, 36, 36], 1)
    """
    action = torch.as_tensor(action, dtype=torch.float64)
    batch = action.shape[:-1]
    a = action.reshape(-1, 9)
    b = torch.as_tensor(bounds, dtype=torch.float64).reshape(-1, 6).expand(len(a), 6)
    lo, hi = b[:, :3], b[:, 3:]
    idx = torch.floor((a[:, :3] - lo) / (hi - lo) * voxels).long().clamp(0, voxels - 1)
    q = a[:, 3:7] / a[:, 3:7].norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)  # w >= 0, as PerAct
    xyzw = q[:, [1, 2, 3, 0]].numpy()
    euler = Rotation.from_quat(xyzw).as_euler("xyz", degrees=True) + 180.0
    res = 360.0 / rotation_bins
    rot = np.around(euler / res).astype(np.int64) % rotation_bins
    return {
        "translation": idx.reshape(*batch, 3),
        "rotation": torch.from_numpy(rot).reshape(*batch, 3),
        "gripper": (a[:, 7] > 0.5).long().reshape(batch),
        "collision": (a[:, 8] > 0.5).long().reshape(batch),
    }


def decode_action(
    translation: torch.Tensor,
    rotation: torch.Tensor,
    gripper: torch.Tensor,
    collision: torch.Tensor,
    bounds: torch.Tensor,
    voxels: int,
    rotation_bins: int = 72,
) -> torch.Tensor:
    """Head indices -> env actions ``[*B, 9]`` (float32): voxel centre, bin-centre rotation.

    Examples:
        >>> act = decode_action(torch.tensor([50, 50, 50]), torch.tensor([36, 36, 36]),
        ...                     torch.tensor(1), torch.tensor(0), torch.tensor([-1.0, -1, 0, 1, 1, 1]), 100)
        >>> [round(v, 3) for v in act.tolist()]
        [0.01, 0.01, 0.505, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    """
    translation = torch.as_tensor(translation)
    batch = translation.shape[:-1]
    t = translation.reshape(-1, 3).double()
    n = len(t)
    b = torch.as_tensor(bounds, dtype=torch.float64).reshape(-1, 6).expand(n, 6)
    lo, hi = b[:, :3], b[:, 3:]
    pos = lo + (t + 0.5) * (hi - lo) / voxels
    res = 360.0 / rotation_bins
    euler = torch.as_tensor(rotation).reshape(-1, 3).double().numpy() * res - 180.0
    xyzw = Rotation.from_euler("xyz", euler, degrees=True).as_quat()
    q = torch.from_numpy(xyzw[:, [3, 0, 1, 2]])
    q = torch.where(q[:, :1] < 0, -q, q)
    g = torch.as_tensor(gripper).reshape(-1, 1).double()
    c = torch.as_tensor(collision).reshape(-1, 1).double()
    return torch.cat([pos, q, g, c], -1).float().reshape(*batch, 9)


class KeyframeActionDecoder(TensorDictModuleBase):
    """Reads ``("action_index", head)`` (from the selector) and the scene bounds; writes ``"action"``.

    Args:
        voxels: the translation grid's ``V``.
        rotation_bins: ``R`` per euler axis (PerAct: 72, 5 degrees).
        bounds: fixed scene bounds, or ``None`` to read ``("observation", "scene_bounds")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action_index": {"translation": torch.tensor([0, 0, 0]),
        ...     "rotation": torch.tensor([36, 36, 36]), "gripper": torch.tensor(1),
        ...     "collision": torch.tensor(1)}}, batch_size=[])
        >>> KeyframeActionDecoder(10, bounds=(0.0, 0, 0, 1, 1, 1))(td)["action"][:3].tolist()
        [0.05000000074505806, 0.05000000074505806, 0.05000000074505806]
    """

    def __init__(
        self,
        voxels: int,
        rotation_bins: int = 72,
        bounds: tuple[float, float, float, float, float, float] | None = None,
    ) -> None:
        super().__init__()
        self.voxels, self.rotation_bins = int(voxels), int(rotation_bins)
        self.bounds = None if bounds is None else torch.tensor(bounds, dtype=torch.float32)
        self.in_keys = [
            ("action_index", h) for h in ("translation", "rotation", "gripper", "collision")
        ]
        if bounds is None:
            self.in_keys.append(("observation", "scene_bounds"))
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        t, r, g, c = (tensordict.get(k) for k in self.in_keys[:4])
        bounds = self.bounds if self.bounds is not None else tensordict.get(self.in_keys[4])
        action = decode_action(t, r, g, c, bounds, self.voxels, self.rotation_bins)
        tensordict.set("action", action.to(t.device))
        return tensordict
