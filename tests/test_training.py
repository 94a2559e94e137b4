"""Training: BC loss, SE(3) augmentation, batch preparation, and the trainer (real demos).

Two real PickCube-v1 expert episodes are recorded once for the module (as tests/test_demos.py
does); :func:`uatorchrl.training.trainer.train` runs a tiny actor (16^3 voxels) for a few steps on them.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from uatorchrl.checkpoint import CheckpointError
from uatorchrl.cli import run
from uatorchrl.config import TrainConfig, load_config
from uatorchrl.data.augmentation import augment_keyframes, quat_multiply, se3_augment, yaw_matrix
from uatorchrl.modules import VoxelActor, VoxelActorConfig, Voxelizer, encode_action
from uatorchrl.training import bc_loss, head_metrics, learning_rate, prepare_batch
from uatorchrl.training.learning_curve import plot_learning_curve, read_scalars
from uatorchrl.training.trainer import train

torch.set_num_threads(1)

TASK = "PickCube-v1"
SPLIT = "calib"  # the shared session demos (tests/conftest.py)
REPO = Path(__file__).resolve().parents[1]
TINY = dict(
    voxels=16, patch=4, feat_dim=8, n_latents=8, latent_dim=16, depth=1, heads=2, head_hidden=32
)
TINY_ARGS = [
    "model.voxels=16",
    "model.patch=4",
    "model.feat_dim=8",
    "model.n_latents=8",
    "model.latent_dim=16",
    "model.depth=1",
    "model.heads=2",
    "model.head_hidden=32",
    "model.lang_dim=16",
]


def _quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(*q.shape[:-1], 3, 3)


# ---------------------------------------------------------------------- loss / metrics
def test_bc_loss_is_the_sum_of_cross_entropies():
    g = torch.Generator().manual_seed(0)
    b, v, r = 3, 4, 12
    logits = {
        "translation": torch.randn(b, v, v, v, generator=g),
        "rotation": torch.randn(b, 3, r, generator=g),
        "gripper": torch.randn(b, 2, generator=g),
        "collision": torch.randn(b, 2, generator=g),
    }
    labels = {
        "translation": torch.randint(0, v, (b, 3), generator=g),
        "rotation": torch.randint(0, r, (b, 3), generator=g),
        "gripper": torch.randint(0, 2, (b,), generator=g),
        "collision": torch.randint(0, 2, (b,), generator=g),
    }
    t = labels["translation"]
    flat_t = (t[:, 0] * v + t[:, 1]) * v + t[:, 2]
    expected = {
        "translation": F.cross_entropy(logits["translation"].reshape(b, -1), flat_t),
        "rotation": sum(
            F.cross_entropy(logits["rotation"][:, a], labels["rotation"][:, a]) for a in range(3)
        ),
        "gripper": F.cross_entropy(logits["gripper"], labels["gripper"]),
        "collision": F.cross_entropy(logits["collision"], labels["collision"]),
    }
    loss, parts = bc_loss(logits, labels)
    torch.testing.assert_close(loss, sum(expected.values()))
    for head, value in expected.items():
        torch.testing.assert_close(parts[head], value)

    from tensordict import TensorDict

    td = TensorDict({("logits", h): x for h, x in logits.items()}, batch_size=[b])
    torch.testing.assert_close(bc_loss(td, labels)[0], loss)


def test_head_metrics_accuracy_and_translation_error():
    v = 10
    logits = {
        "translation": torch.zeros(2, v, v, v),
        "rotation": torch.zeros(2, 3, 8),
        "gripper": torch.tensor([[1.0, 0.0], [0.0, 1.0]]),
        "collision": torch.tensor([[1.0, 0.0], [1.0, 0.0]]),
    }
    logits["translation"][0, 1, 2, 3] = 5.0  # right
    logits["translation"][1, 4, 2, 3] = 5.0  # 3 voxels off on x
    logits["rotation"][:, :, 2] = 1.0
    labels = {
        "translation": torch.tensor([[1, 2, 3], [1, 2, 3]]),
        "rotation": torch.tensor([[2, 2, 2], [2, 0, 2]]),
        "gripper": torch.tensor([0, 1]),
        "collision": torch.tensor([0, 1]),
    }
    m = head_metrics(logits, labels, torch.tensor([0.0, 0, 0, 1, 1, 1]), v)
    assert m["translation_acc"] == pytest.approx(0.5)
    assert m["translation_error_cm"] == pytest.approx((0 + 30.0) / 2)
    assert m["rotation_acc"] == pytest.approx(0.5)
    assert m["rotation_axis_acc"] == pytest.approx(5 / 6)
    assert m["gripper_acc"] == pytest.approx(1.0)
    assert m["collision_acc"] == pytest.approx(0.5)


# ---------------------------------------------------------------------- augmentation
def _random_actions(b: int, g: torch.Generator) -> torch.Tensor:
    pos = torch.rand(b, 3, generator=g) * 0.6 + 0.2  # inside [0, 1]^3, away from the faces
    q = torch.randn(b, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    rest = torch.randint(0, 2, (b, 2), generator=g).float()
    return torch.cat([pos, q, rest], -1)


def test_augmentation_is_one_rigid_transform_of_points_and_target():
    g = torch.Generator().manual_seed(1)
    b = 16
    bounds = torch.tensor([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    action = _random_actions(b, g)
    # points rigidly attached to the gripper: a fixed offset in the target's frame
    offsets = torch.randn(b, 5, 3, generator=g) * 0.05
    rot = _quat_to_matrix(action[:, 3:7])
    xyz = action[:, None, :3] + offsets @ rot.transpose(-1, -2)
    xyz = torch.cat([xyz, torch.rand(b, 20, 3, generator=g)], 1)
    valid = torch.ones(b, 25, dtype=torch.bool)
    valid[:, -3:] = False
    res = se3_augment(xyz, valid, action, bounds, torch.Generator().manual_seed(2))

    assert res.applied.all()
    yaw_deg = torch.rad2deg(res.yaw)
    assert (yaw_deg.abs() <= 45 + 1e-4).all()
    torch.testing.assert_close(yaw_deg / 5, (yaw_deg / 5).round(), atol=1e-4, rtol=0)
    assert (res.shift.abs() <= 0.125 + 1e-6).all()
    assert (res.yaw != 0).any()
    new_rot = _quat_to_matrix(res.action[:, 3:7])
    # the attached points keep their pose relative to the (transformed) target
    rel = (res.xyz[:, :5] - res.action[:, None, :3]) @ new_rot
    torch.testing.assert_close(rel, offsets, atol=1e-5, rtol=0)
    # orientation rotated by the yaw: R' = Rz(yaw) R
    torch.testing.assert_close(new_rot, yaw_matrix(res.yaw) @ rot, atol=1e-5, rtol=0)
    # invalid points are untouched, gripper / collision untouched
    torch.testing.assert_close(res.xyz[:, -3:], xyz[:, -3:])
    torch.testing.assert_close(res.action[:, 7:], action[:, 7:])
    # the yaw is about the box centre: the centre only moves by the shift
    centre = torch.full((b, 1, 3), 0.5)
    moved = se3_augment(
        centre, None, action, bounds, torch.Generator().manual_seed(2)
    ).xyz  # same draws
    torch.testing.assert_close(moved[:, 0], 0.5 + res.shift, atol=1e-6, rtol=0)


def test_augmentation_keeps_target_in_bounds_and_falls_back_to_identity():
    g = torch.Generator().manual_seed(3)
    b = 64
    bounds = torch.tensor([-0.5, -0.5, 0.0, 0.5, 0.5, 1.0])
    action = _random_actions(b, g)
    action[:, :3] = action[:, :3] - torch.tensor([0.5, 0.5, 0.0])
    action[:8, :2] = 0.49  # near a corner: many draws leave the box
    res = se3_augment(torch.rand(b, 4, 3, generator=g), None, action, bounds, g, max_tries=20)
    lo, hi = bounds[:3], bounds[3:]
    assert ((res.action[:, :3] >= lo - 1e-6) & (res.action[:, :3] <= hi + 1e-6)).all()

    # a target that no draw can keep inside (a zero-width margin, large shifts): unchanged
    tight = action.clone()
    tight[:, :3] = torch.tensor([0.5, 0.5, 1.0])  # on the far corner
    xyz = torch.rand(b, 4, 3, generator=g)
    out = se3_augment(xyz, None, tight, bounds, g, translation_fraction=1.0, max_tries=1)
    keep = ~out.applied
    assert keep.any()
    torch.testing.assert_close(out.action[keep], tight[keep])
    torch.testing.assert_close(out.xyz[keep], xyz[keep])
    assert (out.yaw[keep] == 0).all() and (out.shift[keep] == 0).all()


def test_augmentation_with_zero_magnitudes_is_the_identity():
    g = torch.Generator().manual_seed(4)
    action = _random_actions(8, g)
    xyz = torch.rand(8, 30, 3, generator=g)
    res = se3_augment(
        xyz, None, action, torch.tensor([0.0, 0, 0, 1, 1, 1]), g,
        translation_fraction=0.0, max_yaw_deg=0.0,
    )  # fmt: skip
    torch.testing.assert_close(res.xyz, xyz)
    torch.testing.assert_close(res.action, action)
    assert res.applied.all()
    identity = torch.tensor([1.0, 0, 0, 0]).expand(8, 4)
    torch.testing.assert_close(quat_multiply(identity, action[:, 3:7]), action[:, 3:7])


def test_augmentation_is_seeded():
    action = _random_actions(4, torch.Generator().manual_seed(5))
    xyz = torch.rand(4, 10, 3)
    bounds = torch.tensor([0.0, 0, 0, 1, 1, 1])
    a = se3_augment(xyz, None, action, bounds, torch.Generator().manual_seed(9))
    b = se3_augment(xyz, None, action, bounds, torch.Generator().manual_seed(9))
    torch.testing.assert_close(a.action, b.action)
    torch.testing.assert_close(a.xyz, b.xyz)


# ---------------------------------------------------------------------- real demos
@pytest.fixture(scope="session")
def demo_root(pickcube_demos):
    """2 real expert episodes (tests/conftest.py: the calibration split, recorded once for the
    session; the trainer reads whichever split it is given)."""
    return pickcube_demos[0]


def test_prepare_batch_on_real_keyframes(demo_root):
    from uatorchrl.data.demos import load_demos

    demos = load_demos(demo_root, TASK, SPLIT)
    cfg = VoxelActorConfig(lang_dim=16, **TINY)
    vox = Voxelizer(cfg.voxels)
    kb = demos[torch.arange(demos.batch_size[0])]
    td, labels = prepare_batch(kb, vox, cfg, augment=False)
    n = kb.batch_size[0]
    assert td["voxel_grid"].shape == (n, 10, 16, 16, 16)
    ref = encode_action(kb["action"], kb["observation", "scene_bounds"], 16, cfg.rotation_bins)
    for head in ref:
        assert torch.equal(labels[head], ref[head])
    out = VoxelActor(cfg)(td)
    loss, _ = bc_loss(out, labels)
    assert torch.isfinite(loss)

    g = torch.Generator().manual_seed(0)
    td_aug, labels_aug = prepare_batch(kb, vox, cfg, augment=True, generator=g)
    bounds = kb["observation", "scene_bounds"]
    pos = td_aug["action"][:, :3]
    assert ((pos >= bounds[:, :3] - 1e-6) & (pos <= bounds[:, 3:] + 1e-6)).all()
    assert not torch.equal(td_aug["action"], kb["action"])
    aug = augment_keyframes(kb, torch.Generator().manual_seed(0))
    torch.testing.assert_close(aug["action"], td_aug["action"])
    with pytest.raises(ValueError, match="voxels=16"):
        prepare_batch(kb, Voxelizer(8), cfg)


def _overrides(demo_root, out, *extra):
    return [
        f"demos={demo_root}",
        f"tasks=[{TASK}]",
        f"split={SPLIT}",
        f"out={out}",
        "batch=2",
        "val_every=2",
        "checkpoint_every=2",
        "log_every=1",
        "progress=false",
        "device=cpu",
        *TINY_ARGS,
        *extra,
    ]


def _cfg(demo_root, out, *extra) -> TrainConfig:
    return load_config(TrainConfig, None, _overrides(demo_root, out, *extra))


def _csv_steps(path: Path) -> list[int]:
    return [int(line.split(",")[0]) for line in path.read_text().splitlines() if line]


def test_train_runs_resumes_and_checks_checkpoints(demo_root, tmp_path):
    out = tmp_path / "run"
    res = train(_cfg(demo_root, out, "steps=3"))
    ckpt_path = out / "checkpoint.pt"
    assert res["step"] == 3 and ckpt_path.exists()
    ckpt = torch.load(ckpt_path, weights_only=False)
    assert ckpt["step"] == 3 and ckpt["config"]["voxels"] == 16
    assert ckpt["encoder"]["vocabulary"] and sum(len(v) for v in ckpt["held_out"].values()) == 1
    loss_csv = out / "logs" / "scalars" / "train" / "loss.csv"
    assert _csv_steps(loss_csv) == [1, 2, 3]
    assert (out / "logs" / "scalars" / "val" / "translation_error_cm.csv").exists()
    assert {"translation_acc", "translation_error_cm", "gripper_acc"} <= set(res["val"])
    assert math.isfinite(res["val"]["loss"])

    with pytest.raises(CheckpointError, match="resume=true"):
        train(_cfg(demo_root, out, "steps=5"))
    res = train(_cfg(demo_root, out, "steps=5", "resume=true"))
    assert res["step"] == 5
    assert torch.load(ckpt_path, weights_only=False)["step"] == 5
    assert _csv_steps(loss_csv) == [1, 2, 3, 4, 5]
    # the exported policy loads on its own and carries the run's facts
    from uatorchrl.checkpoint import load_actor

    actor, info = load_actor(out / "policy.pt")
    assert info["metadata"]["steps"] == 5 and info["metadata"]["wall_seconds"] > 0
    assert actor.config.voxels == 16
    assert plot_learning_curve(out).exists()

    # resuming is exact: 3 + 2 steps == 5 steps straight
    straight = tmp_path / "straight"
    train(_cfg(demo_root, straight, "steps=5"))
    a = torch.load(ckpt_path, weights_only=False)["model"]
    b = torch.load(straight / "checkpoint.pt", weights_only=False)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], msg=k)

    # a config mismatch names the file and the differing field
    with pytest.raises(CheckpointError, match=r"config differs.*checkpoint\.pt.*voxels"):
        train(_cfg(demo_root, out, "steps=6", "resume=true", "model.voxels=32"))
    # the command line reports it as one error line and status 2 (another checkpoint's tasks)
    assert run("train", _overrides(demo_root, out, "resume=true", "tasks=[PushCube-v1]")) == 2

    # a corrupt file names the file
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"cannot read checkpoint .*bad.*checkpoint\.pt"):
        train(_cfg(demo_root, bad, "steps=6", "resume=true"))


def test_read_scalars_keeps_the_last_value_of_a_repeated_step(tmp_path):
    d = tmp_path / "logs" / "scalars" / "train"
    d.mkdir(parents=True)
    (d / "loss.csv").write_text("1,5.0\n2,4.0\n3,3.0\n2,4.5\n3,3.5\n4,2.0\n")
    assert read_scalars(tmp_path)["train/loss"] == [(1, 5.0), (2, 4.5), (3, 3.5), (4, 2.0)]


def test_cosine_schedule_hand_values():
    assert [learning_rate(s, 2.0, "cosine", 4, 104) for s in range(4)] == [0.5, 1.0, 1.5, 2.0]
    assert learning_rate(54, 2.0, "cosine", 4, 104) == pytest.approx(1.0)  # half-way
    assert learning_rate(104, 2.0, "cosine", 4, 104) == pytest.approx(0.0, abs=1e-12)
    assert learning_rate(50, 2.0, "constant", 4, 104) == 2.0


def _lr_rows(out: Path) -> list[tuple[int, float]]:
    rows = (out / "logs" / "scalars" / "train" / "lr.csv").read_text().splitlines()
    return [(int(a), float(b)) for a, b in (r.split(",") for r in rows if r)]


def test_a_finished_cosine_run_extends_by_a_warm_restart(demo_root, tmp_path):
    out = tmp_path / "cos"
    cosine = ("lr_schedule=cosine", "lr=0.004", "warmup=1")
    train(_cfg(demo_root, out, "steps=3", *cosine))
    # mid-run the schedule is fixed: a changed steps would make the rate jump
    mid = tmp_path / "mid"
    train(_cfg(demo_root, mid, "steps=4", "time_limit_minutes=0", *cosine))
    with pytest.raises(CheckpointError, match=r"at step 0 of a schedule with steps=4"):
        train(_cfg(demo_root, mid, "steps=8", "resume=true", *cosine))
    with pytest.raises(CheckpointError, match="set steps above 3"):
        train(_cfg(demo_root, out, "steps=3", "resume=true", "lr_schedule=cosine", "lr=0.002"))

    res = train(
        _cfg(demo_root, out, "steps=7", "resume=true", "lr_schedule=cosine", "lr=0.002", "warmup=2")
    )
    assert res["step"] == 7
    # hand values: cycle 1 warms up in 1 step to 0.004, then a cosine over 2 steps (0.004,
    # 0.002); cycle 2 restarts at step 3: 2 warm-up steps to 0.002, a cosine over its last 2
    hand = [0.004, 0.004, 0.002, 0.001, 0.002, 0.002, 0.001]
    steps, rates = zip(*_lr_rows(out))
    assert steps == (1, 2, 3, 4, 5, 6, 7)
    assert rates == pytest.approx(hand, abs=1e-12)
    # the first cycle's end is kept as a snapshot, with the weights the run had at step 3
    snap = torch.load(out / "policy_step3.pt", weights_only=False)
    assert [p.name for p in res["snapshots"]] == ["policy_step3.pt"]
    assert snap["metadata"]["steps"] == 3
    assert [c["end"] for c in snap["metadata"]["lr_cycles"]] == [3, 7]
    first = tmp_path / "first"
    train(_cfg(demo_root, first, "steps=3", *cosine))
    ref = torch.load(first / "checkpoint.pt", weights_only=False)["model"]
    for k, v in ref.items():
        torch.testing.assert_close(snap["model"][k], v, msg=k)
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert [(c["start"], c["end"], c["lr"]) for c in ckpt["lr_cycles"]] == [
        (0, 3, 0.004),
        (3, 7, 0.002),
    ]
    # resuming the extended run with its own settings is a plain resume
    assert (
        train(
            _cfg(
                demo_root,
                out,
                "steps=7",
                "resume=true",
                "lr_schedule=cosine",
                "lr=0.002",
                "warmup=2",
            )
        )["step"]
        == 7
    )


def test_time_limit_stops_checkpointed_and_resumes(demo_root, tmp_path):
    out = tmp_path / "limited"
    res = train(_cfg(demo_root, out, "steps=4", "time_limit_minutes=0"))
    assert res["step"] == 0 and (out / "checkpoint.pt").exists()
    assert torch.load(out / "policy.pt", weights_only=False)["metadata"]["of_steps"] == 4
    res = train(_cfg(demo_root, out, "steps=2", "resume=true", "snapshots=[0.5]"))
    assert res["step"] == 2
    assert [p.name for p in res["snapshots"]] == ["policy_step1.pt"]
    assert torch.load(out / "policy_step1.pt", weights_only=False)["metadata"]["steps"] == 1


def test_a_resumed_run_keeps_its_held_out_episodes(demo_root):
    # re-recorded demos can differ in a few seeds, which moves a fresh split: the checkpoint's
    # held-out episodes stay held out (never trained on), those missing from the demos drop out
    from uatorchrl.data.demos import load_demos
    from uatorchrl.training.trainer import load_keyframes

    cfg = _cfg(demo_root, "unused")
    _, _, fresh, _, _ = load_keyframes(cfg, [TASK])
    seeds = sorted(int(s) for s in load_demos(demo_root, TASK, SPLIT)["episode_seed"].unique())
    other = [s for s in seeds if s not in fresh[TASK]]
    assert len(seeds) == 2 and len(other) == 1
    train_kf, val_kf, held, _, val_tasks = load_keyframes(
        cfg, [TASK], {TASK: other + [123_456_789]}
    )
    assert val_tasks == [TASK] * val_kf.batch_size[0]
    assert held == {TASK: other}
    assert set(val_kf["episode_seed"].flatten().tolist()) == set(other)
    assert not set(train_kf["episode_seed"].flatten().tolist()) & set(other)


def test_validation_per_task_is_each_task_s_own_validation(demo_root, tmp_path):
    from uatorchrl.checkpoint import load_actor
    from uatorchrl.training.trainer import load_keyframes, model_config, validate

    out = tmp_path / "run"
    cfg = _cfg(demo_root, out, "steps=1")
    train(cfg)  # its validation is logged per task too
    assert (out / "logs" / "scalars" / "val_task" / TASK / "translation_acc.csv").exists()
    assert f"val_task/{TASK}/translation_error_cm" in read_scalars(out)  # drawn per task
    actor, _ = load_actor(out / "policy.pt")
    model_cfg = model_config(cfg)
    vox = Voxelizer(model_cfg.voxels)
    kf = load_keyframes(cfg, [TASK])[0]  # the training keyframes: more of them than held out
    n = kf.batch_size[0]
    labels = ["A" if i % 3 else "B" for i in range(n)]  # two made-up tasks, interleaved
    got = validate(actor, kf, vox, model_cfg, cfg, labels)
    for t in ("A", "B"):
        idx = torch.tensor([i for i, x in enumerate(labels) if x == t])
        assert got["per_task"][t] == pytest.approx(validate(actor, kf[idx], vox, model_cfg, cfg))
    plain = validate(actor, kf, vox, model_cfg, cfg)  # the mean over tasks is the plain mean
    assert "per_task" not in plain
    assert {k: got[k] for k in plain} == pytest.approx(plain, rel=1e-5)


def test_fine_tuning_starts_from_the_init_weights_on_a_subset(demo_root, tmp_path):
    from uatorchrl.errors import ConfigError
    from uatorchrl.training.trainer import load_keyframes

    base = tmp_path / "base"
    train(_cfg(demo_root, base, "steps=3"))
    init = torch.load(base / "policy.pt", weights_only=False)
    # lr 0: one step leaves the weights where init had them; the model.* defaults (a larger
    # actor) give way to init's config, the vocabulary is init's
    args = [f"demos={demo_root}", f"tasks=[{TASK}]", f"split={SPLIT}", "batch=2", "steps=1",
            "lr=0", "progress=false", "augment=false", f"init={base / 'policy.pt'}"]  # fmt: skip
    ft = tmp_path / "ft"
    res = train(load_config(TrainConfig, None, [*args, f"out={ft}"]))
    ckpt = torch.load(ft / "checkpoint.pt", weights_only=False)
    assert res["step"] == 1 and ckpt["config"] == init["config"]
    assert ckpt["encoder"] == init["encoder"]
    for k, v in init["model"].items():
        torch.testing.assert_close(ckpt["model"][k], v, msg=k)
    meta = torch.load(ft / "policy.pt", weights_only=False)["metadata"]
    assert meta["init"]["path"] == str(base / "policy.pt") and len(meta["init"]["sha256"]) == 64
    # with a learning rate the weights move
    ft2 = tmp_path / "ft2"
    train(load_config(TrainConfig, None, [*args, "lr=1e-2", f"out={ft2}"]))
    moved = torch.load(ft2 / "checkpoint.pt", weights_only=False)["model"]
    assert any(not torch.equal(moved[k], v) for k, v in init["model"].items())
    # a task init never saw, or a missing file, is one clear error
    with pytest.raises(ConfigError, match="was trained on"):
        train(load_config(TrainConfig, None, [*args, "tasks=[PushCube-v1]", f"out={tmp_path}/x"]))
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        train(
            load_config(TrainConfig, None, [*args, f"init={tmp_path}/none.pt", f"out={tmp_path}/y"])
        )

    # episodes_per_task: the first N of the episodes not held out (the demos hold 2: 1 is held)
    train_kf, _, held, _, _ = load_keyframes(
        _cfg(demo_root, "unused", "episodes_per_task=1"), [TASK]
    )
    all_kf, _, _, _, _ = load_keyframes(_cfg(demo_root, "unused"), [TASK])
    assert set(train_kf["episode_seed"].flatten().tolist()) == set(
        all_kf["episode_seed"].flatten().tolist()
    )
    assert not set(train_kf["episode_seed"].flatten().tolist()) & set(held[TASK])
    with pytest.raises(ConfigError, match=r"episodes_per_task=2.*fewer train episodes"):
        load_keyframes(_cfg(demo_root, "unused", "episodes_per_task=2"), [TASK])
    with pytest.raises(ConfigError, match="episodes_per_task must be >= 1"):
        load_keyframes(_cfg(demo_root, "unused", "episodes_per_task=0"), [TASK])
