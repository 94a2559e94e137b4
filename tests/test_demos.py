"""Demonstration storage: generation, resume, manifest, loading, replay (real simulation).

One PickCube-v1 env is built for the module (Vulkan start-up costs seconds) and 2 + 1 expert
episodes are simulated; the other generation tests replace the expert by a stub that returns
stored keyframes, so they cost no simulation.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from uatorchrl.cli import run
from uatorchrl.data import demos as demos_mod
from uatorchrl.data.demos import (
    DemoDataError,
    DemoGenerationError,
    DemosNotFoundError,
    DemoWriter,
    generate_demos,
    load_demos,
    load_episodes,
    load_manifest,
    manifest_table,
    reference_failures,
)
from uatorchrl.data.recorder import ExpertEpisode, replay_episode
from uatorchrl.data.splits import (
    CALIB_EPISODES,
    SPLIT_SEED_BASE,
    SPLIT_SIZE,
    SPLITS,
    check_split,
    split_of_seed,
    split_seeds,
)
from uatorchrl.errors import ConfigError

torch.set_num_threads(1)

TASK = "PickCube-v1"
SPLIT = "calib"
BASE = SPLIT_SEED_BASE[SPLIT]
REPO = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------- no simulation
def test_splits_are_disjoint():
    ranges = {s: set(split_seeds(s, 0, 1000)) for s in SPLITS}
    for a in SPLITS:
        for b in SPLITS:
            if a != b:
                assert not ranges[a] & ranges[b]
    bases = sorted(SPLIT_SEED_BASE.values())
    assert all(hi - lo >= SPLIT_SIZE for lo, hi in zip(bases, bases[1:]))
    assert next(split_seeds("test", start=7)) == SPLIT_SEED_BASE["test"] + 7
    assert split_of_seed(SPLIT_SEED_BASE["calib"] + 3) == "calib"
    assert max(SPLIT_SEED_BASE.values()) + SPLIT_SIZE < 2**31  # a valid ManiSkill seed
    assert CALIB_EPISODES == 25


def test_unknown_split_is_a_clear_error(tmp_path):
    for call in (
        lambda: check_split("val"),
        lambda: split_seeds("val"),
        lambda: DemoWriter(tmp_path, TASK, "val"),
        lambda: generate_demos(tmp_path, TASK, "val", 1),
        lambda: load_demos(tmp_path, TASK, "val"),
    ):
        with pytest.raises(ValueError, match="unknown split 'val'.*train, calib, test"):
            call()
    with pytest.raises(ValueError, match="offsets"):
        split_seeds("train", start=-1)


def test_missing_directory_is_a_clear_error(tmp_path):
    root = tmp_path / "nowhere"
    with pytest.raises(
        DemosNotFoundError, match=r"uatorchrl demos tasks=\[PickCube-v1\] split=calib"
    ) as info:
        load_demos(root, TASK, SPLIT)
    assert str(root) in str(info.value)


# ---------------------------------------------------------------------- simulation
@pytest.fixture(scope="session")
def env(pickcube_env):
    """The session's PickCube-v1 keyframe env (tests/conftest.py)."""
    return pickcube_env


@pytest.fixture(scope="session")
def demo_root(pickcube_demos):
    """2 real expert episodes of the calibration split (tests/conftest.py; shared: tests copy it
    to modify it)."""
    return pickcube_demos


def _copy(demo_root, tmp_path) -> Path:
    dst = tmp_path / "demos"
    shutil.copytree(demo_root[0], dst)
    return dst


def _stub_recorder(episode_td, fail=(), calls=None):
    """An expert stub: successful episodes made of stored keyframes, failures for ``fail``."""

    def record(env, seed):
        if calls is not None:
            calls.append(seed)
        if seed in fail:
            return ExpertEpisode(TASK, seed, success=False, keyframes=[episode_td[0].clone()])
        kfs = [episode_td[i].clone() for i in range(episode_td.shape[0])]
        return ExpertEpisode(TASK, seed, success=True, keyframes=kfs)

    return record


def _stub_replay(monkeypatch, fail=()):
    """Replays stubbed too: a stub expert's keyframes come from another seed's episode, so a real
    replay would fail; ``fail`` lists the seeds whose replay should fail."""

    def replay(env, seed, actions):
        ok = torch.tensor([[seed not in fail]])
        return TensorDict({"next": {"success": ok}}, batch_size=[1])

    monkeypatch.setattr(demos_mod, "replay_episode", replay)


def test_generate_and_load(demo_root, env):
    root, summary = demo_root
    assert len(summary.kept) == 2 and summary.recorded == summary.kept
    assert all(split_of_seed(s) == SPLIT for s in summary.kept)
    assert summary.attempted == 2 + len(summary.skipped)
    episodes = load_episodes(root, TASK, SPLIT)
    assert len(episodes) == 2
    n = env.n_points
    for seed, ep in zip(summary.kept, episodes):
        k = ep.shape[0]
        assert k >= 2 and (root / TASK / SPLIT / f"{seed:08d}").is_dir()
        pc = ep["observation", "point_cloud"]
        assert pc["xyz"].shape == (k, n, 3) and pc["xyz"].dtype == torch.float32
        assert pc["rgb"].shape == (k, n, 3) and pc["rgb"].dtype == torch.uint8
        assert pc["valid"].shape == (k, n) and pc["valid"].dtype == torch.bool
        assert pc["valid"].any(-1).all()
        assert isinstance(pc["xyz"], MemoryMappedTensor)
        assert ep["observation", "proprio"].shape == (k, 4)
        assert ep["observation", "tcp_pose"].shape == (k, 7)
        assert ep["action"].shape == (k, 9) and ep["action"].dtype == torch.float32
        assert (ep["episode_seed"] == seed).all() and ep["episode_seed"].shape == (k, 1)
        assert torch.equal(ep["keyframe"].view(-1), torch.arange(k))
        phrasings = env.spec_task.instructions  # the env varies the phrasing with the seed
        assert list(ep["language_instruction"]) == [phrasings[seed % len(phrasings)]] * k
        assert list(ep["task"]) == [env.spec_task.env_id] * k
        for action in ep["action"]:
            assert env.action_spec.is_in(action), action
            env.check_action(action)  # raises on an invalid action
            assert abs(float(action[3:7].norm()) - 1) < 1e-3

    demos = load_demos(root, TASK, SPLIT)
    total = sum(ep.shape[0] for ep in episodes)
    assert demos.batch_size == (total,)
    assert demos["episode_seed"].view(-1).tolist() == [
        s for s, ep in zip(summary.kept, episodes) for _ in range(ep.shape[0])
    ]
    assert demos[1]["observation", "point_cloud", "xyz"].shape == (n, 3)
    assert isinstance(demos[1]["observation", "point_cloud", "xyz"], MemoryMappedTensor)
    first = summary.kept[0]
    assert (
        demos[1]["language_instruction"]
        == env.spec_task.instructions[first % len(env.spec_task.instructions)]
    )
    flat = load_demos(root, TASK, SPLIT, contiguous=True)
    assert flat.batch_size == (total,)
    assert torch.equal(flat["action"], demos["action"])
    assert torch.equal(
        flat["observation", "point_cloud", "xyz"], demos["observation", "point_cloud", "xyz"]
    )


def test_manifest(demo_root, env):
    root, summary = demo_root
    manifest = load_manifest(root)
    entry = manifest["tasks"][TASK]["splits"][SPLIT]
    assert sorted(int(s) for s in entry["kept"]) == summary.kept
    versions = entry["versions"]
    for pkg in ("torch", "torchrl", "tensordict", "mani_skill", "sapien", "numpy"):
        assert versions[pkg], pkg
    cams = entry["env"]["cameras"]
    assert [c["name"] for c in cams] == [c.name for c in env.cameras]
    for c in cams:
        assert len(c["eye"]) == 3 and len(c["target"]) == 3 and c["width"] * c["height"] > 0
        assert c["fov"] > 0
    assert entry["env"]["n_points"] == env.n_points == sum(c["width"] * c["height"] for c in cams)
    assert manifest["tasks"][TASK]["task_spec"]["env_id"] == env.spec_task.env_id
    for e in entry["kept"].values():
        assert e["keyframes"] >= 2 and e["record_s"] > 0 and e["bytes"] > 0
    assert entry["summary"]["kept"] == 2 and entry["summary"]["seconds_per_attempt"] > 0


def test_resume_records_only_missing_and_cleans_partial(demo_root, env, tmp_path, monkeypatch):
    root = _copy(demo_root, tmp_path)
    split_dir = root / TASK / SPLIT
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = split_dir / f".tmp-{BASE + 99:08d}-{dead.pid}"
    stale.mkdir()
    (stale / "half.memmap").write_bytes(b"\0" * 16)
    assert len(load_episodes(root, TASK, SPLIT)) == 2  # a temp dir is never an episode

    calls = []
    real = demos_mod.record_expert_episode
    monkeypatch.setattr(
        demos_mod, "record_expert_episode", lambda e, s: calls.append(s) or real(e, s)
    )
    _stub_replay(monkeypatch)
    summary = generate_demos(root, TASK, SPLIT, 3, env=env, progress=False)
    first = demo_root[1].kept
    assert not set(calls) & set(first)  # finished seeds are not run again
    assert len(summary.recorded) == 1 and len(summary.kept) == 3
    assert len(calls) == 1 + len([s for s in summary.skipped if s > max(first)])
    assert not stale.exists()
    assert len(load_episodes(root, TASK, SPLIT)) == 3

    # complete already: nothing is simulated and no env is even built
    def no_env(self):
        raise AssertionError("no env needed")

    monkeypatch.setattr(DemoWriter, "make_env", no_env)
    calls.clear()
    again = generate_demos(root, TASK, SPLIT, 3, progress=False)
    assert calls == [] and again.kept == summary.kept and again.recorded == []


def test_failed_experts_are_skipped_and_listed(demo_root, env, tmp_path, monkeypatch):
    template = load_episodes(demo_root[0], TASK, SPLIT)[0]
    root, calls = tmp_path / "demos", []
    monkeypatch.setattr(
        demos_mod, "record_expert_episode", _stub_recorder(template, fail={BASE + 1}, calls=calls)
    )
    _stub_replay(monkeypatch)
    summary = generate_demos(root, TASK, SPLIT, 2, env=env, progress=False)
    assert summary.kept == [BASE, BASE + 2] and summary.skipped == [BASE + 1]
    assert summary.attempted == 3 and calls == [BASE, BASE + 1, BASE + 2]
    entry = load_manifest(root)["tasks"][TASK]["splits"][SPLIT]
    assert list(entry["skipped"]) == [str(BASE + 1)]
    assert "expert failed" in entry["skipped"][str(BASE + 1)]["reason"]
    assert not (root / TASK / SPLIT / f"{BASE + 1:08d}").exists()
    calls.clear()
    generate_demos(root, TASK, SPLIT, 2, env=env, progress=False)
    assert calls == []  # a failed seed is not retried on resume

    monkeypatch.setattr(
        demos_mod,
        "record_expert_episode",
        _stub_recorder(template, fail=set(range(BASE, BASE + 99))),
    )
    _stub_replay(monkeypatch)
    with pytest.raises(DemoGenerationError, match=r"only 2 of 5 .*max_attempts=4"):
        generate_demos(root, TASK, SPLIT, 5, env=env, max_attempts=4, progress=False)


def test_known_failures_of_a_reference_manifest_are_not_run_again(
    demo_root, env, tmp_path, monkeypatch
):
    template = load_episodes(demo_root[0], TASK, SPLIT)[0]
    first, calls = tmp_path / "first", []
    monkeypatch.setattr(
        demos_mod, "record_expert_episode", _stub_recorder(template, fail={BASE + 1}, calls=calls)
    )
    _stub_replay(monkeypatch, fail={BASE + 2})
    generate_demos(first, TASK, SPLIT, 2, env=env, progress=False)
    assert calls == [BASE, BASE + 1, BASE + 2, BASE + 3]
    known = reference_failures(first / "manifest.json", TASK, SPLIT)
    assert set(known) == {BASE + 1, BASE + 2}
    assert known[BASE + 2].startswith("replay failed")

    # regenerating from the reference runs only its kept seeds; the skips keep their reasons
    again, calls = tmp_path / "again", []
    monkeypatch.setattr(
        demos_mod, "record_expert_episode", _stub_recorder(template, fail=set(), calls=calls)
    )
    _stub_replay(monkeypatch)
    summary = generate_demos(again, TASK, SPLIT, 2, env=env, progress=False, known_failures=known)
    assert calls == [BASE, BASE + 3]
    assert summary.kept == [BASE, BASE + 3] and summary.skipped == [BASE + 1, BASE + 2]
    entry = load_manifest(again)["tasks"][TASK]["splits"][SPLIT]
    reason = entry["skipped"][str(BASE + 2)]["reason"]
    assert reason.startswith("replay failed") and reason.endswith("[not re-run]")
    assert "| 2 | 4 | 1 | 1 |" in manifest_table(load_manifest(again))
    # the tag is not doubled when a regenerated manifest is the next reference
    assert reference_failures(again / "manifest.json", TASK, SPLIT) == known
    # a seed the reference kept but that fails now is skipped as usual; the next seed fills in
    third, calls = tmp_path / "third", []
    monkeypatch.setattr(
        demos_mod, "record_expert_episode", _stub_recorder(template, fail={BASE + 3}, calls=calls)
    )
    summary = generate_demos(third, TASK, SPLIT, 2, env=env, progress=False, known_failures=known)
    assert calls == [BASE, BASE + 3, BASE + 4] and summary.kept == [BASE, BASE + 4]
    with pytest.raises(ConfigError, match="reference manifest .* not found"):
        reference_failures(tmp_path / "none.json", TASK, SPLIT)


def test_failed_replays_are_skipped_and_listed(demo_root, env, tmp_path, monkeypatch):
    template = load_episodes(demo_root[0], TASK, SPLIT)[0]
    root = tmp_path / "demos"
    monkeypatch.setattr(demos_mod, "record_expert_episode", _stub_recorder(template))
    _stub_replay(monkeypatch, fail={BASE})
    summary = generate_demos(root, TASK, SPLIT, 2, env=env, progress=False)
    assert summary.kept == [BASE + 1, BASE + 2] and summary.skipped == [BASE]
    entry = load_manifest(root)["tasks"][TASK]["splits"][SPLIT]
    assert entry["skipped"][str(BASE)]["reason"].startswith("replay failed")
    assert entry["summary"]["replay_failed"] == 1 and entry["summary"]["seeds_tried"] == 3
    assert all(e["replayed"] for e in entry["kept"].values())
    # verify_replay=False keeps an expert success without replaying it
    other = tmp_path / "other"
    summary = generate_demos(other, TASK, SPLIT, 1, env=env, progress=False, verify_replay=False)
    assert summary.kept == [BASE]
    assert not load_manifest(other)["tasks"][TASK]["splits"][SPLIT]["kept"][str(BASE)]["replayed"]


def test_interrupted_write_leaves_no_half_episode(demo_root, env, tmp_path, monkeypatch):
    template = load_episodes(demo_root[0], TASK, SPLIT)[0]
    root = tmp_path / "demos"
    monkeypatch.setattr(demos_mod, "record_expert_episode", _stub_recorder(template))
    _stub_replay(monkeypatch)
    real_write = demos_mod._write_json_atomic

    def interrupt(path, data):
        if path.name == demos_mod.EPISODE_META:
            raise KeyboardInterrupt
        real_write(path, data)

    monkeypatch.setattr(demos_mod, "_write_json_atomic", interrupt)
    with pytest.raises(KeyboardInterrupt):
        generate_demos(root, TASK, SPLIT, 1, env=env, progress=False)
    assert [p.name for p in (root / TASK / SPLIT).iterdir()] == []
    monkeypatch.setattr(demos_mod, "_write_json_atomic", real_write)
    summary = generate_demos(root, TASK, SPLIT, 1, env=env, progress=False)
    assert summary.recorded == [BASE]
    ep = load_episodes(root, TASK, SPLIT)[0]
    assert torch.equal(ep["action"], template["action"])


def test_episodes_of_another_schema_are_refused(demo_root, env, tmp_path, monkeypatch):
    template = load_episodes(demo_root[0], TASK, SPLIT)[0]
    root = tmp_path / "demos"
    monkeypatch.setattr(demos_mod, "record_expert_episode", _stub_recorder(template))
    _stub_replay(monkeypatch)
    generate_demos(root, TASK, SPLIT, 1, env=env, progress=False)
    changed = template.clone()
    changed.set(("observation", "extra"), torch.zeros(changed.shape[0], 2))
    monkeypatch.setattr(demos_mod, "record_expert_episode", _stub_recorder(changed))
    _stub_replay(monkeypatch)
    with pytest.raises(ValueError, match="other entries.*observation/extra"):
        generate_demos(root, TASK, SPLIT, 2, env=env, progress=False)
    assert len(load_episodes(root, TASK, SPLIT)) == 1
    changed.memmap(root / TASK / SPLIT / f"{BASE + 7:08d}")  # written by another tool
    with pytest.warns(UserWarning, match="does not list"):
        with pytest.raises(ValueError, match=rf"episodes \[{BASE + 7}\].*other entries"):
            load_episodes(root, TASK, SPLIT)


def test_resume_refuses_a_changed_task_spec(demo_root, env, tmp_path, monkeypatch):
    root = _copy(demo_root, tmp_path)
    template = load_episodes(root, TASK, SPLIT)[0]
    monkeypatch.setattr(demos_mod, "record_expert_episode", _stub_recorder(template))
    _stub_replay(monkeypatch)
    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["tasks"][TASK]["task_spec"]["notes"] = "edited"  # documentation: allowed
    path.write_text(json.dumps(manifest))
    assert len(generate_demos(root, TASK, SPLIT, 3, env=env, progress=False).recorded) == 1
    manifest = json.loads(path.read_text())
    manifest["tasks"][TASK]["task_spec"]["scene_bounds"][0] -= 0.1
    path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="task spec.*scene_bounds"):
        generate_demos(root, TASK, SPLIT, 4, env=env, progress=False)


def test_version_and_format_mismatch(demo_root, env, tmp_path, monkeypatch):
    root = _copy(demo_root, tmp_path)
    path = root / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["tasks"][TASK]["splits"][SPLIT]["versions"]["mani_skill"] = "0.0.0"
    path.write_text(json.dumps(manifest))
    with pytest.warns(UserWarning, match="other package versions"):
        load_demos(root, TASK, SPLIT)
    monkeypatch.setattr(
        demos_mod,
        "record_expert_episode",
        _stub_recorder(load_episodes(root, TASK, SPLIT, check_versions=False)[0]),
    )
    _stub_replay(monkeypatch)
    with pytest.raises(ValueError, match="package versions.*mani_skill"):
        generate_demos(root, TASK, SPLIT, 3, env=env, progress=False)
    manifest["format_version"] = 999
    path.write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="format version 999"):
        load_demos(root, TASK, SPLIT)


def test_command_resumes_without_simulating(demo_root, tmp_path, monkeypatch, capsys):
    root = _copy(demo_root, tmp_path)
    monkeypatch.setattr(DemoWriter, "make_env", lambda self: pytest.fail("nothing to record"))
    argv = [f"tasks=[{TASK}]", f"split={SPLIT}", "episodes=2", f"out={root}", "progress=false"]
    rc = run("demos", argv)
    out = capsys.readouterr().out
    assert rc == 0 and f"{TASK}/{SPLIT}: kept 2/" in out and "keyframes/episode" in out
    assert run("demos", ["tasks=[NoSuchTask-v0]", f"out={root}"]) == 2
    assert "unknown task" in capsys.readouterr().err


def test_replay_loaded_episode(demo_root, env):
    root, summary = demo_root
    ep = load_episodes(root, TASK, SPLIT)[0]
    rollout = replay_episode(env, summary.kept[0], ep["action"])
    assert bool(rollout["next", "success"][-1])
    assert torch.allclose(
        rollout["observation", "tcp_pose"][0], ep["observation", "tcp_pose"][0], atol=1e-4
    )


@pytest.mark.parametrize("voxels", [48, 100])
def test_expert_keyframes_survive_encode_decode(demo_root, env, voxels):
    # What the policy can execute is a voxel centre and bin-centre rotation: the experts'
    # keyframes, quantised to the cpu config's 48^3 grid (PerAct's 100^3) and decoded back,
    # must still solve the task, or no policy trained on these labels could.
    from uatorchrl.modules.decoder import decode_action, encode_action

    root, summary = demo_root
    for seed, ep in zip(summary.kept, load_episodes(root, TASK, SPLIT)):
        bounds = ep["observation", "scene_bounds"]
        labels = encode_action(ep["action"], bounds, voxels)
        decoded = decode_action(
            labels["translation"],
            labels["rotation"],
            labels["gripper"],
            labels["collision"],
            bounds,
            voxels,
        )
        voxel = float((bounds[0, 3:] - bounds[0, :3]).max()) / voxels
        assert (decoded[:, :3] - ep["action"][:, :3]).abs().max() <= voxel / 2 + 1e-6
        rollout = replay_episode(env, seed, decoded)
        assert bool(rollout["next", "success"][-1]), f"seed {seed} fails after quantisation"


def test_demos_under_a_variation_say_so_and_do_not_mix(demo_root, env, tmp_path):
    """Demos recorded under a variation carry it (manifest and episode.json), and a split of
    nominal demos refuses episodes of another variation."""
    nominal = _copy(demo_root, tmp_path)
    env.set_variation("distractors")
    try:
        with pytest.raises(DemoDataError, match="variation"):
            generate_demos(nominal, TASK, SPLIT, 3, env=env, progress=False)
        root = tmp_path / "varied"
        summary = generate_demos(root, TASK, SPLIT, 1, env=env, progress=False)
    finally:
        env.set_variation(None)  # the session's env is nominal for every other test
    assert len(summary.kept) == 1
    entry = json.loads((root / "manifest.json").read_text())["tasks"][TASK]["splits"][SPLIT]
    assert entry["env"]["variation"]["name"].startswith("distractors")
    (seed_dir,) = [p for p in (root / TASK / SPLIT).iterdir() if p.is_dir()]
    meta = json.loads((seed_dir / "episode.json").read_text())
    placed = [d for d in meta["variation"]["distractors"] if d["placed"]]
    assert 1 <= len(placed) <= 4 and meta["variation"]["episode_seed"] == meta["seed"]
    # the nominal split's manifest has no variation key (made before variations existed)
    entry = json.loads((nominal / "manifest.json").read_text())["tasks"][TASK]["splits"][SPLIT]
    assert "variation" not in entry["env"]


def test_the_expert_s_plan_of_zero_waypoints_runs_nothing():
    """The recording solver runs ManiSkill's solutions: a successful mplib plan of zero
    waypoints must not reach ManiSkill's follow_path (it raises UnboundLocalError on it); any
    other plan does."""
    import numpy as np

    from uatorchrl.data.recorder import _recording_solver_class

    cls = _recording_solver_class(recorder=None)
    solver = cls.__new__(cls)  # no env: a step or any read of the solver's state would raise
    empty = {"status": "Success", "position": np.zeros((0, 7)), "velocity": np.zeros((0, 7))}
    assert solver.follow_path(empty) == "reached"
    assert solver.follow_path(empty, refine_steps=3) == "reached"
    with pytest.raises(AttributeError):  # a real path goes on to ManiSkill's, which steps
        solver.follow_path({"position": np.zeros((2, 7)), "velocity": np.zeros((2, 7))})
