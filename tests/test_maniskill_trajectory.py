"""ManiSkill trajectory files (.h5 + .json) in and out of the demo layout.

The sim tests share one PickCube-v1 keyframe env and one file of 3 episodes recorded by
ManiSkill's own motion-planning runner (CPU sim); the keyframe-extraction and bad-file tests
run no simulation.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch

from uatorchrl.data.demos import load_episodes, load_manifest
from uatorchrl.data.maniskill_trajectory import (
    Keyframe,
    ManiSkillTrajectoryError,
    SceneMismatchError,
    export_trajectories,
    extract_keyframes,
    import_trajectories,
)
from uatorchrl.errors import UatorchrlError

TASK = "PickCube-v1"
N_EPISODES = 3


# ---------------------------------------------------------------------- no simulation
def test_extract_keyframes_known_answer():
    # Speed per state: a move resting at 5, a move resting at 10-12 where the gripper closes
    # (command changes at action 12; the arm shakes a little while closing), a last move still
    # under way at the end (state 20).
    speed = np.array(
        [0, 0.5, 1, 0.5, 0.05, 0.02, 0.5, 1, 0.5, 0.05, 0.01, 0.01, 0.01, 0.02, 0.01, 0.03]
        + [0.5, 1, 1, 0.5, 0.3]
    )
    qvel = np.stack([speed, -0.5 * speed], axis=1)  # two joints
    qpos = np.cumsum(qvel, axis=0) * 0.05  # 20 Hz control
    gripper = np.where(np.arange(20) < 12, 1.0, -1.0)
    assert extract_keyframes(gripper, qpos, qvel) == [
        Keyframe(5, 1.0, "rest"),
        Keyframe(12, -1.0, "gripper"),  # the rest at 10 merged into the gripper change
        Keyframe(20, -1.0, "end"),
    ]
    # A close before any move (StackPyramid's expert) is a keyframe at the initial pose; a
    # trajectory that never moves after it has no end keyframe.
    still = np.zeros((5, 2))
    assert extract_keyframes(-np.ones(4), still, still) == [Keyframe(0, -1.0, "gripper")]
    assert extract_keyframes(np.ones(4), still, still) == []
    # The closed command of LiftPegUpright's expert (-0.6) is closed too.
    assert [k.reason for k in extract_keyframes(np.r_[1, -0.6, -0.6], still[:4], still[:4])] == [
        "gripper"
    ]


def _fake_file(path, env_id=TASK, seeds=(0,), control_mode="pd_joint_pos", json_file=True):
    h5 = path / "fake.h5"
    with h5py.File(h5, "w") as f:
        for i in range(len(seeds)):
            f.create_dataset(f"traj_{i}/actions", data=np.zeros((2, 8), np.float32))
    if json_file:
        meta = {
            "env_info": {
                "env_id": env_id,
                "env_kwargs": {"obs_mode": "none", "control_mode": control_mode},
            },
            "episodes": [
                {
                    "episode_id": i,
                    "episode_seed": s,
                    "control_mode": control_mode,
                    "elapsed_steps": 2,
                    "reset_kwargs": {"seed": s},
                }
                for i, s in enumerate(seeds)
            ],
        }
        h5.with_suffix(".json").write_text(json.dumps(meta))
    return h5


def test_bad_files_are_clear_errors(tmp_path):
    root = tmp_path / "root"
    cases = [
        (_fake_file(tmp_path, json_file=False), {}, r"fake\.json is missing.*copy it"),
        (tmp_path / "nope.h5", {}, r"does not exist: record one with .*motionplanning"),
        (tmp_path / "fake.json", {}, r"pass the \.h5 file"),
    ]
    for path, kwargs, match in cases:
        with pytest.raises(ManiSkillTrajectoryError, match=match):
            import_trajectories(path, root, "train", progress=False, **kwargs)
    h5 = _fake_file(tmp_path, env_id="PushCube-v1")
    with pytest.raises(ManiSkillTrajectoryError, match=r"'PushCube-v1'.*pass task='PushCube-v1'"):
        import_trajectories(h5, root, "train", task=TASK, progress=False)
    h5 = _fake_file(tmp_path, env_id="OpenCabinetDrawer-v1")
    with pytest.raises(ManiSkillTrajectoryError, match="does not register.*record one of those"):
        import_trajectories(h5, root, "train", progress=False)
    h5 = _fake_file(tmp_path, control_mode="pd_ee_delta_pose")
    with pytest.raises(UatorchrlError, match="control mode 'pd_ee_delta_pose'.*pd_joint_pos"):
        import_trajectories(h5, root, "train", progress=False)
    h5 = _fake_file(tmp_path, seeds=(0, 1))
    with pytest.raises(ManiSkillTrajectoryError, match=r"not test seeds.*split 'train'"):
        import_trajectories(h5, root, "test", progress=False)
    assert not (root / TASK).exists()  # nothing was written


# ---------------------------------------------------------------------- simulation
@pytest.fixture(scope="session")
def env(pickcube_env):
    """The session's PickCube-v1 keyframe env (tests/conftest.py)."""
    return pickcube_env


@pytest.fixture(scope="module")
def maniskill_file(tmp_path_factory):
    """3 successful PickCube-v1 episodes from ManiSkill's own motion-planning runner."""
    out = tmp_path_factory.mktemp("maniskill")
    cmd = [sys.executable, "-m", "mani_skill.examples.motionplanning.panda.run", "-e", TASK]
    cmd += ["-n", str(N_EPISODES), "-b", "cpu", "--only-count-success"]
    cmd += ["--record-dir", str(out), "--traj-name", "pick"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    path = out / TASK / "motionplanning" / "pick.h5"
    assert path.is_file() and path.with_suffix(".json").is_file()
    return path


@pytest.fixture(scope="module")
def imported(maniskill_file, env, tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    summary = import_trajectories(maniskill_file, root, "train", env=env, progress=False)
    return root, summary


def _replay(path, *flags) -> str:
    from mani_skill.trajectory import replay_trajectory

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        replay_trajectory.main(replay_trajectory.parse_args(["--traj-path", str(path), *flags]))
    return out.getvalue()


@pytest.mark.sim
def test_import_keeps_faithful_episodes(imported, maniskill_file, env):
    root, summary = imported
    # PickCube's expert replays faithfully from its keyframes on every seed.
    assert summary.kept == summary.recorded == list(range(N_EPISODES)), summary.reasons
    assert summary.skipped == [] and summary.keyframes == [3] * N_EPISODES
    episodes = load_episodes(root, TASK, "train")
    assert len(episodes) == N_EPISODES
    for seed, ep in enumerate(episodes):
        k = ep.shape[0]
        assert ep["action"].shape == (k, 9) and ep["action"].dtype == torch.float32
        assert ep["episode_seed"].flatten().tolist() == [seed] * k
        assert ep["keyframe"].flatten().tolist() == list(range(k))
        # reach (open), grasp (close), carry to the goal (closed); planned without obstacles
        assert ep["action"][:, 7].tolist() == [1.0, 0.0, 0.0]
        assert ep["action"][:, 8].tolist() == [1.0] * k
        assert torch.allclose(ep["action"][:, 3:7].norm(dim=-1), torch.ones(k), atol=1e-4)
        n = sum(c.width * c.height for c in env.cameras)
        assert ep["observation", "point_cloud", "xyz"].shape == (k, n, 3)
        assert ep[0]["task"] == TASK
    entry = load_manifest(root)["tasks"][TASK]["splits"]["train"]
    assert entry["summary"]["kept"] == N_EPISODES
    # resumable: a second import redoes nothing
    again = import_trajectories(maniskill_file, root, "train", env=env, progress=False)
    assert again.kept == summary.kept and again.recorded == []


@pytest.mark.sim
@pytest.mark.workers
def test_export_replays_in_maniskill(imported, env, tmp_path):
    root, _ = imported
    out = tmp_path / "ours.h5"
    summary = export_trajectories(root, TASK, "train", out, env=env, progress=False)
    assert summary.exported == list(range(N_EPISODES)) and summary.skipped == {}
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["env_info"]["env_id"] == TASK
    assert [e["episode_seed"] for e in meta["episodes"]] == summary.exported
    with h5py.File(out) as f:
        for i, steps in enumerate(summary.steps):
            traj = f[f"traj_{i}"]
            assert traj["actions"].shape == (steps, 8)
            assert traj["env_states/articulations/panda"].shape == (steps + 1, 31)
            assert traj["env_states/actors/cube"].shape == (steps + 1, 13)
            assert bool(traj["success"][-1])
    pattern = rf"Replayed {N_EPISODES} episodes, {N_EPISODES}/{N_EPISODES}="
    assert re.search(pattern, _replay(out)), "replay by actions failed"
    assert re.search(pattern, _replay(out, "--use-env-states")), "replay by env states failed"


@pytest.mark.sim
def test_scene_mismatch_is_a_clear_error(maniskill_file, env, tmp_path):
    bad = tmp_path / "moved.h5"
    shutil.copy(maniskill_file, bad)
    shutil.copy(maniskill_file.with_suffix(".json"), bad.with_suffix(".json"))
    with h5py.File(bad, "r+") as f:
        f["traj_0/env_states/actors/cube"][0, 0] += 0.05  # the cube 5 cm off its seeded place
    with pytest.raises(SceneMismatchError, match=r"actors/cube differs.*-b cpu"):
        import_trajectories(bad, tmp_path / "root", "train", env=env, progress=False)
    meta = json.loads(bad.with_suffix(".json").read_text())
    meta["env_info"]["env_kwargs"]["robot_init_qpos_noise"] = 0.0
    bad.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ManiSkillTrajectoryError, match="robot_init_qpos_noise.*record without"):
        import_trajectories(bad, tmp_path / "root2", "train", env=env, progress=False)


@pytest.mark.sim
def test_import_without_env_states(maniskill_file, env, tmp_path):
    # RecordEpisode(record_env_state=False) files: the states come from replaying the actions.
    path = tmp_path / "nostates.h5"
    shutil.copy(maniskill_file, path)
    shutil.copy(maniskill_file.with_suffix(".json"), path.with_suffix(".json"))
    with h5py.File(path, "r+") as f:
        del f["traj_0/env_states"]
    summary = import_trajectories(
        path, tmp_path / "root", "train", max_episodes=1, env=env, progress=False
    )
    assert summary.kept == [0] and summary.keyframes == [3], summary.reasons
