"""Deployment variations (uatorchrl/envs/variations.py) on their own and in the keyframe env.

Sim tests share the session's PickCube env (``pickcube_env``), switch its variation with
``set_variation`` and always switch it off again.
"""

from __future__ import annotations

import contextlib
import json
import math
import pickle

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from uatorchrl.config import DemosConfig, EvaluateConfig, VariationConfig, load_config
from uatorchrl.envs.variations import (
    SALTS,
    CameraShift,
    DepthNoise,
    DistractorSpec,
    Variation,
    apply_depth_noise,
    draw_camera_offset,
    draw_distractors,
    get_variation,
    place_distractors,
    pose_matrix,
    resolve_variation,
    rotation_angle_deg,
    shifted_pose,
    variation_names,
    variation_rng,
)

_CLOUD = ("observation", "point_cloud")


# ---------------------------------------------------------------------- specs and presets
def test_presets_scale_with_magnitude_and_combine():
    assert set(variation_names()) >= {"distractors", "camera_shift", "depth_noise"}
    one, two = get_variation("camera_shift"), get_variation("camera_shift", 2.0)
    assert (one.camera_shift.translation_cm, one.camera_shift.rotation_deg) == (3.0, 3.0)
    assert two.camera_shift.translation_cm == 6.0 and one.camera_shift.calibrated
    assert not get_variation("stale_calibration").camera_shift.calibrated
    assert get_variation("distractors").distractors.count == (1, 4)
    assert get_variation("distractors", 0.5).distractors.count == (1, 2)
    noise = get_variation("depth_noise").depth_noise
    assert noise.sigma_m == 0.003 and abs(noise.drop_fraction - 0.05) < 1e-12
    both = get_variation("distractors+depth_noise", 2.0)
    assert (
        both.parts() == ("distractors", "depth_noise") and both.name == "distractors+depth_noise@2"
    )
    with pytest.raises(KeyError, match="the presets are distractors, camera_shift"):
        get_variation("fog")
    with pytest.raises(ValueError, match="magnitude must be a finite number > 0"):
        get_variation("distractors", 0)
    with pytest.raises(ValueError, match="sets camera_shift twice"):
        get_variation("camera_shift+stale_calibration")


def test_resolve_accepts_every_form_and_off_is_none():
    v = get_variation("distractors+camera_shift")
    assert resolve_variation(None) is None and resolve_variation(Variation()) is None
    assert resolve_variation({"preset": None, "magnitude": 3.0}) is None
    assert resolve_variation(VariationConfig()) is None
    assert resolve_variation("distractors+camera_shift") == v
    assert resolve_variation(v.to_dict()) == v  # metadata reads back (tuples from JSON lists)
    assert resolve_variation(VariationConfig("depth_noise", 2.0)) == get_variation("depth_noise", 2)
    assert pickle.loads(pickle.dumps(v)) == v  # collectors send it to worker processes
    with pytest.raises(TypeError, match="a preset name"):
        resolve_variation(3)
    with pytest.raises(ValueError, match="unknown field"):
        resolve_variation({"distractors": {"cout": [1, 2]}})


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: DistractorSpec(count=(3, 1)), r"count .*min <= max.*e\.g\. count=\(1, 4\)"),
        (lambda: DistractorSpec(count=(0, 40)), r"<= 16"),
        (lambda: DistractorSpec(kinds=()), r"non-empty subset"),
        (lambda: DistractorSpec(size_m=(0.001, 0.02)), r"\[0\.005, 0\.15\]"),
        (lambda: DistractorSpec(colours=("mauve",)), r"unknown colour 'mauve'; use one of"),
        (lambda: DistractorSpec(colours=((2, 0, 0),)), r"triple in \[0, 1\]"),
        (lambda: DistractorSpec(clearance_m=-1), r"clearance_m must be a finite number >= 0"),
        (lambda: DistractorSpec(area=(0.3, 0, 0.1, 0.2)), r"xmin < xmax"),
        (lambda: CameraShift(translation_cm=float("nan")), r"translation_cm must be a finite"),
        (lambda: CameraShift(rotation_deg=90), r"<= 45"),
        (lambda: DepthNoise(sigma_m=-0.1), r"sigma_m must be a finite number >= 0"),
        (lambda: DepthNoise(drop_fraction=1.0), r"drop_fraction must lie in \[0, 1\)"),
        (lambda: Variation(depth_noise=0.3), r"must be a DepthNoise"),
    ],
)
def test_bad_specs_give_clear_errors(make, match):
    with pytest.raises((ValueError, TypeError), match=match):
        make()


def test_config_group_defaults_off_and_takes_a_preset():
    for schema in (DemosConfig, EvaluateConfig):
        assert resolve_variation(load_config(schema).variation) is None
    cfg = load_config(
        EvaluateConfig, overrides=["variation.preset=camera_shift", "variation.magnitude=2"]
    )
    assert resolve_variation(cfg.variation) == get_variation("camera_shift", 2.0)


# ---------------------------------------------------------------------- pure draws
def test_each_part_has_its_own_reproducible_stream():
    a = variation_rng(5, SALTS["camera_shift"]).random(4)
    assert np.array_equal(a, variation_rng(5, SALTS["camera_shift"]).random(4))
    for other in (variation_rng(6, SALTS["camera_shift"]), variation_rng(5, SALTS["depth_noise"])):
        assert not np.array_equal(a, other.random(4))
    assert not np.array_equal(
        variation_rng(5, SALTS["depth_noise"], 0).random(4),
        variation_rng(5, SALTS["depth_noise"], 1).random(4),
    )


def test_placement_keeps_every_clearance():
    spec = DistractorSpec(count=(4, 4))
    keepout = [(-0.12, -0.05, -0.08, -0.01), (0.10, 0.10, 0.15, 0.14)]
    centres = [np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2]) for b in keepout]
    robot, area = np.array([-0.615, 0.0]), (-0.3, -0.35, 0.35, 0.35)
    for seed in range(20):
        ds = draw_distractors(spec, variation_rng(seed, SALTS["distractors"]))
        poses = place_distractors(
            ds, spec, area, keepout, robot, variation_rng(seed, SALTS["placement"])
        )
        again = place_distractors(
            ds, spec, area, keepout, robot, variation_rng(seed, SALTS["placement"])
        )
        assert poses == again and all(p is not None for p in poses)
        for i, (d, (x, y, _)) in enumerate(zip(ds, poses)):
            xy, r = np.array([x, y]), d.radius
            assert area[0] + r <= x <= area[2] - r and area[1] + r <= y <= area[3] - r
            for b in keepout:  # outside each box grown by the clearance and the footprint
                dx = max(b[0] - x, 0, x - b[2])
                dy = max(b[1] - y, 0, y - b[3])
                assert math.hypot(dx, dy) >= r + spec.clearance_m - 1e-12
            a, b = centres  # and off the corridor between the two objects, as wide as the
            t = np.clip(np.dot(xy - a, b - a) / np.dot(b - a, b - a), 0, 1)  # smaller one
            corridor = r + spec.clearance_m + math.hypot(0.04, 0.04) / 2
            assert np.linalg.norm(xy - (a + t * (b - a))) >= corridor - 1e-12
            assert np.linalg.norm(xy - robot) >= r + spec.robot_clearance_m
            for d2, (x2, y2, _) in list(zip(ds, poses))[:i]:
                assert math.hypot(x - x2, y - y2) >= r + d2.radius + 0.01 - 1e-12
    # no free pose at all: None, not an endless loop
    crowded = place_distractors(
        ds, spec, (0.0, 0.0, 0.05, 0.05), [(0, 0, 0.05, 0.05)], robot, variation_rng(0, 1)
    )
    assert crowded == [None] * len(ds)


def test_camera_offsets_stay_within_the_stated_bounds():
    shift, rng = CameraShift(translation_cm=2.0, rotation_deg=4.0), variation_rng(0, 9)
    q0 = np.array([0.34, 0.29, 0.11, -0.89])
    q0 /= np.linalg.norm(q0)
    lengths, angles = [], []
    for _ in range(500):
        t, axis, angle = draw_camera_offset(shift, rng)
        p, q = shifted_pose([0.45, 0.45, 0.55], q0, t, axis, angle)
        assert np.allclose(p - [0.45, 0.45, 0.55], t)
        assert abs(rotation_angle_deg(q0, q) - math.degrees(angle)) < 1e-6
        lengths.append(np.linalg.norm(t))
        angles.append(math.degrees(angle))
    assert max(lengths) <= 0.02 and max(angles) <= 4.0
    assert max(lengths) > 0.018 and max(angles) > 3.6  # the bounds are reached, not a fraction


def test_depth_noise_moves_points_along_their_rays_and_drops_a_fraction():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.3, 0.3, (20000, 3))
    origins = np.tile([[0.45, 0.45, 0.55]], (20000, 1))
    valid = rng.random(20000) < 0.8
    noise = DepthNoise(sigma_m=0.004, drop_fraction=0.1)
    out, keep = apply_depth_noise(
        xyz, valid, origins, noise, variation_rng(1, SALTS["depth_noise"])
    )
    ray = (xyz - origins) / np.linalg.norm(xyz - origins, axis=1, keepdims=True)
    delta = out - xyz
    along = (delta * ray).sum(1)
    assert np.abs(delta - along[:, None] * ray).max() < 1e-12  # only along the ray
    assert abs(along.std() - 0.004) < 2e-4 and abs(along.mean()) < 1e-4
    assert not (keep & ~valid).any()  # an invalid point stays invalid
    assert abs((valid & ~keep).sum() / valid.sum() - 0.1) < 0.01
    same, _ = apply_depth_noise(xyz, valid, origins, noise, variation_rng(1, SALTS["depth_noise"]))
    assert np.array_equal(out, same)


# ---------------------------------------------------------------------- in the keyframe env
@contextlib.contextmanager
def _varied(env, variation):
    env.set_variation(variation)
    try:
        yield env
    finally:
        env.set_variation(None)


def _reset(env, seed):
    return env.reset(TensorDict(episode_seed=torch.tensor([seed])))


def _same_obs(a, b) -> bool:
    return all(torch.equal(a[(*_CLOUD, k)], b[(*_CLOUD, k)]) for k in ("xyz", "rgb", "valid")) and (
        torch.equal(a["observation", "tcp_pose"], b["observation", "tcp_pose"])
    )


def _names(env) -> dict[int, str]:
    return {i: getattr(a, "name", "") for i, a in env.unwrapped.segmentation_id_map.items()}


def test_off_leaves_the_env_bit_identical(pickcube_env):
    env = pickcube_env
    nominal = _reset(env, 21)
    state = env.unwrapped.get_state()
    actors = sorted(env.unwrapped.scene.actors)
    assert env.variation is None and env.variation_info() is None
    with _varied(env, Variation()):  # a variation with every part off is no variation
        assert env.variation is None and _same_obs(_reset(env, 21), nominal)
    with _varied(env, "distractors+camera_shift+depth_noise"):
        varied = _reset(env, 21)
        assert not _same_obs(varied, nominal)
    back = _reset(env, 21)  # switched off again: the nominal episode, bit for bit
    assert _same_obs(back, nominal) and torch.equal(env.unwrapped.get_state(), state)
    assert sorted(env.unwrapped.scene.actors) == actors


def test_distractors_are_real_free_seen_and_reproducible(pickcube_env):
    env = pickcube_env
    spec = DistractorSpec(count=(3, 4))
    with _varied(env, Variation(distractors=spec)):
        first = _reset(env, 4)
        info = env.variation_info()
        assert 3 <= len(info["distractors"]) <= 4 and all(d["placed"] for d in info["distractors"])
        u = env.unwrapped
        cube, goal = u.cube.pose.p[0, :2].numpy(), u.goal_site.pose.p[0, :2].numpy()
        robot = u.agent.robot.pose.p[0, :2].numpy()
        _, seg, valid = env._last_cloud
        seen = {_names(env).get(int(i)) for i in torch.unique(seg[valid])}
        obstacles = env._collision_points()
        for d in info["distractors"]:
            xy = np.array(d["pose"][:2])
            r = math.hypot(*d["half_extents"][:2]) if d["kind"] != "sphere" else d["size_m"] / 2
            # the task's objects keep their clearance (box half-diagonals: cube 0.028, goal 0.035)
            assert np.linalg.norm(xy - cube) >= r + spec.clearance_m + 0.02
            assert np.linalg.norm(xy - goal) >= r + spec.clearance_m + 0.025
            assert np.linalg.norm(xy - robot) >= r + spec.robot_clearance_m
            actor = u.scene.actors[d["name"]]  # a real actor, where the info says, resting
            assert np.allclose(actor.pose.p[0].numpy(), d["pose"][:3], atol=1e-6)
            assert abs(d["pose"][2] - d["half_extents"][2]) < 1e-9
            assert d["name"] in seen  # rendered into the cloud
            near = np.linalg.norm(obstacles[:, :2] - xy, axis=1) < r + 0.005
            above = obstacles[:, 2] > 0.004  # above the table top
            assert (near & above).sum() > 10  # and an obstacle for collision-aware planning
        # the cloud labels every distractor point 2 and the task's own objects 1
        from uatorchrl.modules.signals import LABEL_KEY, distractor_signals

        label = first.get(LABEL_KEY)
        names = _names(env)
        for i in torch.unique(seg[valid]).tolist():
            name, got = names.get(int(i), ""), set(label[valid & (seg == i)].tolist())
            if name.startswith("distractor_"):
                assert got == {2}, name
            elif name in ("cube", "goal_site"):
                assert got == {1}, name
            else:
                assert got == {0}, name
        assert LABEL_KEY in env.observation_spec.keys(True)
        # a voxel at a distractor's centre is on it; the cube's voxel is on the task object
        bounds = first["observation", "scene_bounds"]
        lo, hi = bounds[:3].double(), bounds[3:].double()

        def voxel(p):
            return ((torch.as_tensor(p[:3], dtype=torch.float64) - lo) / (hi - lo) * 48).long()

        xyz = first["observation", "point_cloud", "xyz"]
        for d in info["distractors"]:
            out = distractor_signals(voxel(d["pose"]), xyz, label, bounds, 48)
            assert float(out["on_distractor"]) == 1.0 and float(out["distractor_cm"]) < 3.1
        out = distractor_signals(voxel(u.cube.pose.p[0].numpy()), xyz, label, bounds, 48)
        assert float(out["on_distractor"]) == 0.0 and float(out["task_cm"]) < 3.1
        again = _reset(env, 4)
        assert _same_obs(again, first) and env.variation_info() == info
        _reset(env, 5)
        assert env.variation_info()["distractors"] != info["distractors"]
    assert LABEL_KEY not in _reset(env, 5).keys(True)  # off: the nominal cloud, no labels
    assert LABEL_KEY not in env.observation_spec.keys(True)


def test_camera_shift_moves_each_camera_by_the_stated_amount(pickcube_env):
    from mani_skill.utils import sapien_utils

    env = pickcube_env
    shift = CameraShift(translation_cm=3.0, rotation_deg=3.0)
    with _varied(env, Variation(camera_shift=shift)):
        shifted = _reset(env, 8)
        info = env.variation_info()["cameras"]
        for c in env.cameras:
            pose = env.unwrapped._sensors[c.name].camera.get_global_pose().raw_pose[0].double()
            nominal = sapien_utils.look_at(c.eye, c.target).raw_pose[0].double()
            moved = (pose[:3] - nominal[:3]).numpy()
            assert np.allclose(moved, info[c.name]["translation_m"], atol=1e-6)
            assert np.linalg.norm(moved) <= 0.03 + 1e-6
            angle = rotation_angle_deg(nominal[3:].numpy(), pose[3:].numpy())
            assert abs(angle - info[c.name]["rotation_deg"]) < 0.05 and angle <= 3.0 + 0.05
        assert max(i["translation_cm"] for i in info.values()) > 0.5  # it did move
        # calibrated: the same world from elsewhere (the table top stays at z = 0, the cube's
        # points around the cube)
        xyz, seg, valid = env._last_cloud
        names = _names(env)
        ids = {n: i for i, n in names.items()}
        central = (xyz[:, :2].abs() < 0.3).all(1)  # the table top, not its edges and legs
        table = valid & (seg == ids["table-workspace"]) & central
        assert int(table.sum()) > 1000 and float(xyz[table][:, 2].abs().max()) < 3e-3
        cube = valid & (seg == ids["cube"])
        centre = env.unwrapped.cube.pose.p[0]
        assert float((xyz[cube] - centre).abs().max()) < 0.02 * math.sqrt(3) + 3e-3
    nominal_obs = _reset(env, 8)
    assert not torch.equal(shifted[(*_CLOUD, "xyz")], nominal_obs[(*_CLOUD, "xyz")])

    # a stale calibration: the same render expressed with the nominal poses, so each camera's
    # points move rigidly by T_nominal @ inv(T_true), and the table top is no longer at z = 0
    with _varied(env, Variation(camera_shift=CameraShift(3.0, 3.0, calibrated=False))):
        _reset(env, 8)
        stale, _, stale_valid = env._last_cloud
        assert torch.equal(stale_valid, valid)
        start = 0
        for c in env.cameras:
            n = c.width * c.height
            i = info[c.name]
            m = pose_matrix(i["nominal_pose"][:3], i["nominal_pose"][3:]) @ np.linalg.inv(
                pose_matrix(i["pose"][:3], i["pose"][3:])
            )
            true = xyz[start : start + n].double().numpy()
            expected = true @ m[:3, :3].T + m[:3, 3]
            assert np.abs(stale[start : start + n].numpy() - expected).max() < 1e-5
            # the true camera centre lands on the nominal eye
            assert np.allclose(
                m[:3, :3] @ i["pose"][:3] + m[:3, 3], i["nominal_pose"][:3], atol=1e-9
            )
            start += n
        assert float(stale[table][:, 2].abs().max()) > 5e-3


def test_depth_noise_perturbs_along_rays_and_drops_points(pickcube_env):
    env = pickcube_env
    nominal = _reset(env, 9)
    clean, _, clean_valid = env._last_cloud
    noise = DepthNoise(sigma_m=0.004, drop_fraction=0.1)
    with _varied(env, Variation(depth_noise=noise)):
        noisy = _reset(env, 9)
        pts, _, keep = env._last_cloud
        obs = noisy[(*_CLOUD, "valid")]
        assert torch.equal(obs, keep) and not (keep & ~clean_valid).any()
        dropped = float((clean_valid & ~keep).sum() / clean_valid.sum())
        assert abs(dropped - 0.1) < 0.01
        assert torch.all(noisy[(*_CLOUD, "xyz")][~keep] == 0)
        assert torch.all(noisy[(*_CLOUD, "rgb")][~keep] == 0)  # dropped as invalid points are
        origins = []
        for c in env.cameras:
            origins.append(torch.tensor(c.eye).expand(c.width * c.height, 3))
        ray = clean.double() - torch.cat(origins).double()
        ray = ray / ray.norm(dim=1, keepdim=True)
        delta = (pts.double() - clean.double())[keep]
        along = (delta * ray[keep]).sum(1)
        assert float((delta - along[:, None] * ray[keep]).abs().max()) < 1e-5
        assert abs(float(along.std()) - 0.004) < 3e-4
        assert _same_obs(_reset(env, 9), noisy)  # reproducible per seed
        stay = torch.cat([noisy["observation", "tcp_pose"], torch.tensor([1.0, 1.0])])
        step = env.step(noisy.set("action", stay))["next"]
        assert not torch.equal(step[(*_CLOUD, "valid")], keep)  # fresh noise per keyframe
    assert _same_obs(_reset(env, 9), nominal)


def test_expert_solves_and_replays_with_distractors(pickcube_env):
    from uatorchrl.data.recorder import record_expert_episode, replay_episode

    env = pickcube_env
    with _varied(env, "distractors"):
        ep = record_expert_episode(env, 0)
        assert ep.success and ep.variation["variation"]["name"] == "distractors@1"
        assert ep.variation["distractors"] and ep.variation["episode_seed"] == 0
        rollout = replay_episode(env, 0, torch.stack([k["action"] for k in ep.keyframes]))
        assert bool(rollout[-1]["next", "success"])
        assert _same_obs(rollout[0], ep.keyframes[0])


def test_bad_variation_fails_before_the_scene_is_built():
    from uatorchrl.envs.keyframe_env import ManiSkillKeyframeEnv

    with pytest.raises(KeyError, match="unknown variation preset 'fog'"):
        ManiSkillKeyframeEnv("PickCube-v1", variation="fog")


def _experts_script():
    from uatorchrl.studies import variation_experts  # noqa: PLC0415

    return variation_experts


def test_the_expert_table_resumes_from_its_json_and_labels_rows_as_the_study_script_reads_them(
    tmp_path, monkeypatch
):
    # scripts/variation_experts.py writes experts.json after every row; a rerun keeps the rows of
    # the same seeds and runs the rest (scripts/run_study.sh's var_experts stage relies on it)
    mod = _experts_script()
    ran = []

    def job(task, variation, seeds, magnitude):
        ran.append((task, variation))
        return {"task": task, "variation": mod._label(variation, magnitude), "episodes": len(seeds),
                "expert_success": 2, "replay_success": 1, "obs_reproduced": 1,
                "distractors_drawn": 0, "distractors_placed": 0, "distractors_moved_episodes": 0,
                "seconds": 0.0, "seeds": {s: {"expert": True} for s in seeds}}  # fmt: skip

    monkeypatch.setattr(mod, "_job", job)
    out = tmp_path / "experts.json"
    args = ["--tasks", "PickCube-v1", "PushCube-v1", "--seeds", "2", "--json", str(out)]
    assert mod.main([*args, "--variations", "distractors"]) == 0
    assert ran == [("PickCube-v1", "distractors"), ("PushCube-v1", "distractors")]
    rows = json.loads(out.read_text())
    assert [r["variation"] for r in rows] == ["distractors@1", "distractors@1"]
    ran.clear()
    assert mod.main([*args, "--variations", "distractors", "depth_noise"]) == 0
    assert ran == [("PickCube-v1", "depth_noise"), ("PushCube-v1", "depth_noise")]
    assert [(r["task"], r["variation"]) for r in json.loads(out.read_text())] == [
        ("PickCube-v1", "distractors@1"), ("PickCube-v1", "depth_noise@1"),
        ("PushCube-v1", "distractors@1"), ("PushCube-v1", "depth_noise@1"),
    ]  # fmt: skip
    ran.clear()  # other seeds: nothing is reused, and the other rows stay in the file
    three = ["--tasks", "PickCube-v1", "--seeds", "3", "--json", str(out)]
    assert mod.main([*three, "--variations", "distractors"]) == 0
    assert ran == [("PickCube-v1", "distractors")]
    rows = json.loads(out.read_text())
    assert [(r["task"], r["variation"], len(r["seeds"])) for r in rows] == [
        ("PickCube-v1", "distractors@1", 3), ("PickCube-v1", "depth_noise@1", 2),
        ("PushCube-v1", "distractors@1", 2), ("PushCube-v1", "depth_noise@1", 2),
    ]  # fmt: skip
