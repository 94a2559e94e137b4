"""Keyframe action encoder/decoder: hand-computed values and round trips."""

from __future__ import annotations

import math

import torch
from scipy.spatial.transform import Rotation

from uatorchrl.modules.decoder import KeyframeActionDecoder, decode_action, encode_action

BOUNDS = torch.tensor([-0.35, -0.35, -0.05, 0.35, 0.35, 0.65])


def test_hand_computed():
    # 90 degrees about z: quaternion (w, x, y, z) = (cos 45, 0, 0, sin 45); euler z = 90 -> bin 54
    q = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]
    a = torch.tensor([0.0, 0.0, 0.3, *q, 0.0, 1.0])
    lab = encode_action(a, BOUNDS, 100)
    assert lab["rotation"].tolist() == [36, 36, 54]  # (0 + 180) / 5, (90 + 180) / 5
    assert lab["translation"].tolist() == [
        50,
        50,
        50,
    ]  # 0.35 / 0.007 = 50, (0.3 + 0.05) / 0.007 = 50
    assert int(lab["gripper"]) == 0 and int(lab["collision"]) == 1
    back = decode_action(
        lab["translation"], lab["rotation"], lab["gripper"], lab["collision"], BOUNDS, 100
    )
    assert torch.allclose(back[3:7], torch.tensor(q, dtype=torch.float32), atol=1e-6)
    assert torch.allclose(back[:3], torch.tensor([0.0035, 0.0035, 0.3035]), atol=1e-6)


def test_round_trip_within_half_a_voxel_and_half_a_bin():
    g = torch.Generator().manual_seed(0)
    n = 500
    pos = BOUNDS[:3] + torch.rand(n, 3, generator=g) * (BOUNDS[3:] - BOUNDS[:3]) * 0.999
    quat = torch.randn(n, 4, generator=g)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    flags = (torch.rand(n, 2, generator=g) > 0.5).float()
    a = torch.cat([pos, quat, flags], -1)
    lab = encode_action(a, BOUNDS, 100)
    back = decode_action(
        lab["translation"], lab["rotation"], lab["gripper"], lab["collision"], BOUNDS, 100
    )
    assert (back[:, :3] - pos).abs().max() <= 0.5 * 0.7 / 100 + 1e-6
    # each euler angle is off by at most half a bin (2.5 degrees, modulo 360) ...
    euler = Rotation.from_quat(quat[:, [1, 2, 3, 0]].double().numpy()).as_euler("xyz", degrees=True)
    err = (euler - (lab["rotation"].double().numpy() * 5.0 - 180.0) + 180.0) % 360.0 - 180.0
    assert abs(err).max() <= 2.5 + 1e-9
    # ... so the rotation is off by at most 3 x 2.5 degrees (three composed elementary rotations)
    r = Rotation.from_quat(back[:, [4, 5, 6, 3]].double().numpy()).inv() * Rotation.from_quat(
        quat[:, [1, 2, 3, 0]].double().numpy()
    )
    assert r.magnitude().max() <= math.radians(7.5) + 1e-6
    assert torch.equal(back[:, 7:], flags)
    # and labels survive decode -> encode exactly
    again = encode_action(back, BOUNDS, 100)
    for head in ("translation", "rotation", "gripper", "collision"):
        assert torch.equal(again[head], lab[head]), head


def test_module_reads_scene_bounds():
    from tensordict import TensorDict

    td = TensorDict(
        {
            "action_index": {
                "translation": torch.tensor([[99, 0, 0]]),
                "rotation": torch.tensor([[36, 36, 36]]),
                "gripper": torch.tensor([1]),
                "collision": torch.tensor([0]),
            },
            "observation": {"scene_bounds": BOUNDS[None]},
        },
        batch_size=[1],
    )
    out = KeyframeActionDecoder(100)(td)["action"]
    assert out.shape == (1, 9)
    assert math.isclose(float(out[0, 0]), 0.35 - 0.0035, abs_tol=1e-6)
