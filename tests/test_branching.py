"""Branching evaluation: the policy against each policy alone, the trees' bookkeeping on a fake
deterministic world (no simulation), a replay that diverges, and real ManiSkill episodes of the
shipped checkpoint branched against each strategy run alone (an abstaining one included)."""

from __future__ import annotations

import math
import queue
from pathlib import Path

import pytest
import torch
from _logs import raw_lines
from tensordict import TensorDict

from uatorchrl.evaluation.branching import BranchBook, BranchDivergenceError, run_branching
from uatorchrl.evaluation.branching_policy import BranchingPolicy
from uatorchrl.evaluation.rollout import EpisodeFolder, run_episodes
from uatorchrl.modules import SuccessModel, TemperatureScaler, VoxelActor, VoxelActorConfig
from uatorchrl.policy import make_policy

ROOT = Path(__file__).resolve().parents[1]
CFG = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16, depth=1, heads=2)
HEADS = ("translation", "rotation", "gripper", "collision")


def _obs(batch: int = 2) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict(
        {
            "observation": {
                "point_cloud": {
                    "xyz": torch.rand(batch, 300, 3, generator=g),
                    "rgb": torch.randint(0, 255, (batch, 300, 3), generator=g, dtype=torch.uint8),
                    "valid": torch.ones(batch, 300, dtype=torch.bool),
                },
                "proprio": torch.zeros(batch, 4),
                "scene_bounds": torch.tensor([[0.0, 0, 0, 1, 1, 1]]).expand(batch, 6),
            },
            "language_instruction": ["pick the cube"] * batch,
            "task": ["PickCube-v1"] * batch,
            "study": {
                "item": torch.arange(batch)[:, None],
                "lead": torch.tensor([[2], [0]])[:batch],
            },
        },
        batch_size=[batch],
    )


def test_branching_policy_runs_each_strategy_and_executes_the_lead():
    torch.manual_seed(0)
    actor = VoxelActor.from_config(CFG)
    scaler = TemperatureScaler(temperatures={"PickCube-v1": 3.0})
    policies = {
        "greedy": make_policy(actor, "greedy", scaler=scaler),
        "ua-uncalibrated": make_policy(actor, "ua-uncalibrated", tau=2.0, scaler=scaler),
        "ua-calibrated": make_policy(actor, "ua-calibrated", tau=2.0, scaler=scaler),
    }
    bp = BranchingPolicy(policies)
    out = bp(_obs())
    alone = {s: p(_obs()) for s, p in policies.items()}
    for s in policies:
        for key in (
            "action",
            ("action_index", "translation"),
            ("signals", "calibrated", "entropy"),
        ):
            k = (key,) if isinstance(key, str) else key
            assert torch.equal(out[("lockstep", s, *k)], alone[s][key]), (s, key)
    # element 0 executes strategy 2, element 1 strategy 0
    assert torch.equal(out["action"][0], alone["ua-calibrated"]["action"][0])
    assert torch.equal(out["action"][1], alone["greedy"]["action"][1])
    assert "voxel_grid" not in out.keys() and "logits" not in out.keys()
    # a waiting worker's frame: zeros of the same structure, without a forward pass
    calls = []
    actor.register_forward_hook(lambda *a: calls.append(1))
    idle = _obs()
    idle["study", "item"] = torch.full((2, 1), -1)
    blank = bp(idle)
    assert not calls and not blank["action"].any()
    assert set(blank.keys(True, True)) == set(out.keys(True, True))
    with pytest.raises(ValueError, match="not indices of the strategies"):
        bad = _obs()
        bad["study", "lead"] = torch.full((2, 1), 3)
        bp(bad)


# ---------------------------------------------------------------------- a fake world
# A deterministic "env": the observation is a function of (seed, executed actions); each
# strategy's discrete choice is a table lookup; an episode ends after LENGTH keyframes, with
# success on seeds that are even. Frames carry what StudyEnv + BranchingPolicy put in them.
LENGTH = 4
STRATEGIES = ["greedy", "s1", "s2", "s3", "s4"]


def _choice(strategy: str, seed: int, k: int, history: tuple) -> int:
    """Seed 10: at keyframe 1 s1 and s2 choose 5, s3 chooses 6, s4 always agrees; at keyframe 2
    of s1's and s2's branch, s2 chooses 7. Seed 11: nobody disagrees."""
    if seed == 10 and k == 1 and strategy in ("s1", "s2"):
        return 5
    if seed == 10 and k == 1 and strategy == "s3":
        return 6
    if seed == 10 and k == 2 and strategy == "s2" and history[1] == 5:
        return 7
    return 1


def _world(seed: int, history: tuple) -> dict:
    g = torch.Generator().manual_seed(hash((seed, *history)) % 2**31)
    return {
        "point_cloud": {
            "xyz": torch.rand(4, 3, generator=g),
            "rgb": torch.randint(0, 255, (4, 3), generator=g, dtype=torch.uint8),
            "valid": torch.ones(4, dtype=torch.bool),
        },
        "tcp_pose": torch.rand(7, generator=g),
        "proprio": torch.tensor([1.0, 0.0, 0.0, 1.0 - len(history)]),
    }


def _outputs(choice: int, k: int) -> dict:
    return {
        "action": torch.tensor([float(choice)] + [0.0] * 8),
        "action_index": {
            "translation": torch.tensor([choice, 0, 0]),
            "greedy_translation": torch.tensor([1, 0, 0]),
            "rotation": torch.zeros(3, dtype=torch.long),
            "gripper": torch.zeros(1, dtype=torch.long),
            "collision": torch.zeros(1, dtype=torch.long),
        },
        "neighbourhood_score": torch.tensor(0.5 + choice),
        "signals": {"max_prob": torch.tensor(0.1 * k + 0.01 * choice)},
    }


def _episode(item: int, seed: int, replay: list, lead: str, strategies: list, alone: bool):
    """The frames a worker returns for one work item (``alone``: a single policy's frames)."""
    history = tuple(int(a[0]) for a in replay)
    frames = []
    for k in range(len(history), LENGTH):
        outs = {s: _outputs(_choice(s, seed, k, history), k) for s in strategies}
        executed = _choice(lead, seed, k, history)
        nxt = history + (executed,)
        done = k + 1 == LENGTH
        td = {
            "study": {"item": torch.tensor([item]), "lead": torch.tensor([0])},
            "episode_seed": torch.tensor([seed]),
            "keyframe": torch.tensor([k]),
            "observation": _world(seed, history),
            **outs[lead],
            "next": {
                "observation": _world(seed, nxt),
                "done": torch.tensor([done]),
                "success": torch.tensor([done and seed % 2 == 0]),
                "truncated": torch.tensor([False]),
                "planning_failed": torch.tensor([k == 1]),
            },
        }
        if not alone:
            td["lockstep"] = outs
        frames.append(TensorDict(td, batch_size=[]).unsqueeze(0))
        history = nxt
    return frames


def _run_book(book: BranchBook, workers: int = 2):
    """Serve the book's items to ``workers`` fake workers, frames interleaved."""
    results, running = [], []
    while not book.finished:
        while len(running) < workers and (item := book.next_item()) is not None:
            lead = book.strategies[item["lead"]]
            running.append(
                iter(
                    _episode(
                        item["id"], item["seed"], item["replay"], lead, book.strategies, alone=False
                    )
                )
            )
        for it in list(running):
            frame = next(it, None)
            if frame is None:
                running.remove(it)
                continue
            results += book.add(frame)
    return results


def _alone(strategy: str, seeds) -> dict[int, dict]:
    folder = EpisodeFolder(seeds)
    out = {}
    for seed in seeds:
        for frame in _episode(0, seed, [], strategy, [strategy], alone=True):
            for res in folder.add(frame):
                out[res["seed"]] = res
    return out


def test_book_splits_three_ways_and_stitches_each_strategy_s_episode():
    seeds = [10, 11]
    pending = {("T", s): seeds for s in STRATEGIES}
    pending["T", "s4"] = [10]  # s4 is not pending on seed 11
    book = BranchBook(pending, STRATEGIES)
    assert book.expected == 9
    results = _run_book(book)
    assert book.finished and not book.nodes
    got = {(s, r["seed"]): r for _, s, r in results}
    assert sorted(got) == sorted((s, x) for (_, s), v in pending.items() for x in v)
    for s in STRATEGIES:
        ref = _alone(s, pending["T", s])
        for seed, want in ref.items():
            res = dict(got[s, seed])
            assert res.pop("task") == "T"
            res.pop("branch"), res.pop("elapsed_seconds"), want.pop("elapsed_seconds")
            assert res == want, (s, seed)
    # seed 10: root {greedy, s1..s4}; at keyframe 1 {s1, s2} (choice 5) and {s3} (choice 6)
    # leave -- three episodes from one -- and s4 never does; at keyframe 2 s2 leaves s1
    branch = {s: got[s, 10]["branch"] for s in STRATEGIES}
    assert branch == {"greedy": 4, "s4": 4, "s1": 2, "s2": 2, "s3": 1}
    assert {s: got[s, 11]["branch"] for s in STRATEGIES[:4]} == dict.fromkeys(STRATEGIES[:4], 4)
    assert got["s2", 10]["digest"] != got["s1", 10]["digest"] != got["greedy", 10]["digest"]
    assert got["s4", 10]["digest"] == got["greedy", 10]["digest"]


def test_book_items_replay_the_lead_s_prefix():
    book = BranchBook({("T", s): [10] for s in STRATEGIES}, STRATEGIES)
    root = book.next_item()
    assert (root["replay"], root["lead"], book.next_item()) == ([], 0, None)
    frames = _episode(root["id"], 10, [], "greedy", STRATEGIES, alone=False)
    book.add(frames[0])
    book.add(frames[1])  # keyframe 1: two groups leave
    a, b = book.next_item(), book.next_item()
    assert [STRATEGIES[x["lead"]] for x in (a, b)] == ["s1", "s3"]
    assert a["replay"] == b["replay"] == [frames[0]["action"][0].tolist()]
    assert book.next_item() is None


def test_a_branch_that_diverged_is_an_error():
    book = BranchBook({("T", s): [10] for s in STRATEGIES}, STRATEGIES)
    root = book.next_item()
    for frame in _episode(root["id"], 10, [], "greedy", STRATEGIES, alone=False)[:2]:
        book.add(frame)
    child = book.next_item()
    first = _episode(child["id"], 10, child["replay"], "s1", STRATEGIES, alone=False)[0]
    first["observation", "tcp_pose"] += 1e-6  # the replay reached another pose
    with pytest.raises(BranchDivergenceError, match="seed 10: the branch of"):
        book.add(first)


def test_book_errors():
    with pytest.raises(ValueError, match="not among the policy's"):
        BranchBook({("T", "boltzmann"): [1]}, STRATEGIES)
    book = BranchBook({("T", "greedy"): [1]}, STRATEGIES)
    stray = _episode(99, 1, [], "greedy", STRATEGIES, alone=False)[0]
    with pytest.raises(RuntimeError, match="not running"):
        book.add(stray)


# ---------------------------------------------------------------------- real episodes
class _ShiftAfterFirst(torch.nn.Module):
    """Greedy's translation voxel at keyframe 0, one voxel further along x from keyframe 1 on."""

    def forward(self, keyframe, translation):
        late = keyframe.reshape(-1)[0] >= 1
        return translation + torch.tensor([1, 0, 0]) * late


@pytest.mark.sim
@pytest.mark.workers
def test_branching_equals_each_strategy_alone_on_the_shipped_checkpoint(pickcube_env):
    # pickcube_env only keeps a renderer alive in this process: the first env of a process
    # costs ~26 CPU-seconds (its first render), a further one ~1 s while another is alive
    from uatorchrl.checkpoint import load_actor

    torch.set_num_threads(1)
    # the six-task model (the default before the 12,000-step one), on which these seeds and
    # settings were chosen
    six = ROOT / "checkpoints" / "six_task"
    actor, _ = load_actor(six / "policy.pt")
    scaler = TemperatureScaler.load(six / "calibration" / "temperatures.json")
    # exact Algorithm 1 with tau 5 moves away from the argmax often: branches are certain
    policies = {
        s: make_policy(actor, s, scaler=scaler, tau=5.0)
        for s in ("greedy", "ua-uncalibrated", "ua-calibrated")
    }
    task, seeds, mk = "PickCube-v1", [2_000_000, 2_000_001], 2
    # ua-calibrated+abstain: a hand-made success model on the raw max probability, its
    # threshold half-way between the two seeds' largest risks under ua-calibrated, so that one
    # seed asks for help (at its first keyframe above it) and the other is accepted
    base = {
        r["seed"]: r for r in run_episodes(task, policies["ua-calibrated"], seeds, max_keyframes=mk)
    }

    def risk(row):  # 1 - sigmoid(8 * max_prob - 2), by hand
        return 1 - 1 / (1 + math.exp(-(8 * row["max_prob"] - 2)))

    peak = {x: max(risk(k) for k in r["keyframe_log"]) for x, r in base.items()}
    assert peak[seeds[0]] != peak[seeds[1]]
    thr = sum(peak.values()) / 2
    model = SuccessModel(("max_prob",), mean=[0.0], scale=[1.0], coef=[8.0], intercept=-2.0)
    policies["ua-calibrated+abstain"] = make_policy(
        actor, "ua-calibrated+abstain", scaler=scaler, tau=5.0, success_model=model,
        help_threshold=thr,
    )  # fmt: skip
    # "late": greedy at keyframe 0, one voxel off greedy's from keyframe 1 on. Its branch resets
    # the real env, replays greedy's keyframe 0 and decides keyframe 1 itself
    from tensordict.nn import TensorDictModule, TensorDictSequential

    stages = list(make_policy(actor, "greedy", scaler=scaler, tau=5.0).module)
    shift = TensorDictModule(_ShiftAfterFirst(), in_keys=["keyframe", ("action_index", "translation")],
                             out_keys=[("action_index", "translation")])  # fmt: skip
    policies["late"] = TensorDictSequential(*stages[:-1], shift, stages[-1])
    policies["late"].shared_stages = 2
    finished = []
    got = run_branching(
        {(task, s): seeds for s in policies},
        policies,
        workers=2,
        max_keyframes={task: mk},  # a per-task cut: the workers' StudyEnv applies it
        on_episode=lambda s, r: finished.append((s, r["seed"])),
    )
    assert sorted(finished) == sorted((s, x) for s in policies for x in seeds)
    branched = 0
    for s, policy in policies.items():
        alone = (
            base
            if s == "ua-calibrated"
            else {r["seed"]: r for r in run_episodes(task, policy, seeds, max_keyframes=mk)}
        )
        for res in got[task, s]:
            res = dict(res)
            branch = res.pop("branch")
            branched += branch < res["keyframes"]
            if s == "late":  # keyframe 0 shared (replayed), the rest its own
                assert branch == 1 and res["keyframes"] >= 2, res["seed"]
                assert res["changed"] == res["keyframes"] - 1
            want = dict(alone[res["seed"]])
            res.pop("elapsed_seconds"), want.pop("elapsed_seconds"), want.pop("worker_pid")
            assert res == want, str(
                (s, {k: (res.get(k), want.get(k)) for k in res if k != "keyframe_log"})
            )
    assert branched  # at least one strategy left another's episode
    # the abstaining episodes against ua-calibrated's keyframe log: it asks at the first keyframe
    # whose risk exceeds the threshold and ends there; an accepted one is ua-calibrated's episode
    abstain = {r["seed"]: r for r in got[task, "ua-calibrated+abstain"]}
    asked = 0
    for x, ref in base.items():
        at = next((k["keyframe"] for k in ref["keyframe_log"] if risk(k) > thr), None)
        r = abstain[x]
        if at is None:
            assert "asked_for_help" not in r
            assert (r["success"], r["keyframes"], r["digest"]) == (
                ref["success"], ref["keyframes"], ref["digest"])  # fmt: skip
        else:
            asked += 1
            assert r["asked_for_help"] and r["help_keyframe"] == at
            assert r["keyframes"] == at + 1 and not r["success"] and not r["truncated"]
            # the keyframes it decided are ua-calibrated's, plus the predictor's risk
            for mine, theirs in zip(r["keyframe_log"], ref["keyframe_log"][: at + 1]):
                assert mine.pop("risk") == pytest.approx(risk(theirs), abs=1e-6)
                if mine["keyframe"] == at:  # nothing planned where it handed over
                    assert mine.pop("planning_failed") is False
                    theirs = {k: v for k, v in theirs.items() if k != "planning_failed"}
                assert mine == theirs
    assert asked == 1


def test_study_env_rejects_seeds_and_videos():
    from uatorchrl.envs.study_env import StudyEnv

    with pytest.raises(ValueError, match="drop \\['episode_seeds'\\]"):
        StudyEnv(queue.Queue(), ["PickCube-v1"], env_kwargs={"episode_seeds": [1]})
    with pytest.raises(KeyError):
        StudyEnv(queue.Queue(), ["NoSuchTask-v1"])


# ---------------------------------------------------------------------- the evaluate recipe
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from uatorchrl.checkpoint import export_policy

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "policy.pt"
    export_policy(VoxelActor.from_config(CFG), path, tasks=["PickCube-v1", "PushCube-v1"])
    return path


def _config(checkpoint, tmp_path, *extra):
    from uatorchrl.config import EvaluateConfig, load_config

    temps = tmp_path / "temperatures.json"
    TemperatureScaler(temperatures={"PickCube-v1": 2.0, "PushCube-v1": 3.0}).save(temps)
    base = [
        f"checkpoint={checkpoint}",
        f"temperatures={temps}",
        "selector_file=null",
        "episodes=2",
        "collector.branching=true",
        "progress=false",
        f"out={tmp_path / 'ev'}",
    ]
    return load_config(EvaluateConfig, None, base + list(extra))


def test_branching_config_errors(tiny_checkpoint, tmp_path):
    from uatorchrl.errors import ConfigError
    from uatorchrl.evaluation.evaluate import resolve

    assert resolve(_config(tiny_checkpoint, tmp_path))["branching"] is True
    for extra, match in (
        ("collector.lockstep=true", "set only one"),
        ("collector.backend=ray", "collector.backend=local"),
        ("video=1", "set video=0"),
    ):
        with pytest.raises(ConfigError, match=match):
            resolve(_config(tiny_checkpoint, tmp_path, extra))


def test_evaluate_records_branching_results_as_rows(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    import json

    from uatorchrl.errors import ConfigError
    from uatorchrl.evaluation import branching
    from uatorchrl.evaluation.evaluate import evaluate, resolve
    from uatorchrl.evaluation.store import fingerprint, read_keyframes

    calls, cuts, limits = [], [], []

    def fake(pending, policies, *, workers, max_keyframes, env_kwargs, on_episode, episode_timeout):
        calls.append((dict(pending), list(policies), workers))
        cuts.append(max_keyframes)
        limits.append(episode_timeout)
        for (task, strategy), seeds in pending.items():
            for seed in seeds:
                log = [{"keyframe": 0, "max_prob": 0.5, "planning_failed": False}]
                on_episode(strategy, {"task": task, "seed": seed, "success": seed % 2 == 0,
                                      "truncated": False, "keyframes": 1, "planning_failures": 0,
                                      "changed": 0, "keyframe_log": log, "digest": "d",
                                      "branch": 1, "elapsed_seconds": 0.1})  # fmt: skip

    monkeypatch.setattr(branching, "run_branching", fake)
    cfg = _config(tiny_checkpoint, tmp_path, "tasks=[PickCube-v1,PushCube-v1]")
    result = evaluate(cfg)
    ((pending, strategies, workers),) = calls  # one pool for every task and strategy
    assert limits == [1800.0]  # collector.episode_timeout_s's default reaches the pool
    assert len(pending) == 6 and strategies == ["greedy", "ua-uncalibrated", "ua-calibrated"]
    out = tmp_path / "ev"
    rows = [json.loads(x) for x in raw_lines(out / "episodes.jsonl")]
    run = resolve(cfg)
    assert len(rows) == 12 and all(
        r["fingerprint"] == fingerprint(run, r["strategy"]) for r in rows
    )
    assert len(read_keyframes(out, rows)) == 12
    assert result["per_task"]["PushCube-v1"]["greedy"]["episodes"] == 2
    # branching changes no fingerprint: a run without it finds nothing left to do
    capsys.readouterr()
    evaluate(_config(tiny_checkpoint, tmp_path, "tasks=[PickCube-v1,PushCube-v1]",
                     "collector.branching=false"))  # fmt: skip
    assert "12 of 12 episodes already" in capsys.readouterr().out and len(calls) == 1
    # per-task cuts reach the pool as {task: cut}, and are a setting the episodes depend on
    assert cuts == [{"PickCube-v1": None, "PushCube-v1": None}]
    cut = ("collector.max_keyframes=10", "collector.max_keyframes_per_task={PickCube-v1: 3}")
    evaluate(_config(tiny_checkpoint, tmp_path, "tasks=[PickCube-v1,PushCube-v1]", *cut))
    assert cuts[-1] == {"PickCube-v1": 3, "PushCube-v1": 10} and len(calls) == 2
    assert "0 of 12 episodes already" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="max_keyframes_per_task.*NoSuchTask-v1"):
        resolve(
            _config(
                tiny_checkpoint, tmp_path, "collector.max_keyframes_per_task={NoSuchTask-v1: 3}"
            )
        )
