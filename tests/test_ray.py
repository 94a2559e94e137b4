"""Distributed evaluation on Ray (``run_episodes(backend="ray")``): the same per-seed outcomes as
the local collector, and loud failures instead of partial results.

A local two-CPU Ray cluster runs the remote collectors. The policy makes the three seeds end
three different ways (expert replay: success; a pose inside the table: every keyframe a planning
failure; staying put: truncated without failures), so equal tables mean each worker really
played its own seeds.
"""

from __future__ import annotations

import os
import sys

import pytest
import torch
from torch import nn

ray = pytest.importorskip("ray", reason='ray is not installed: pip install -e ".[ray]"')

from uatorchrl.data.recorder import record_expert_episode  # noqa: E402
from uatorchrl.errors import ConfigError, UatorchrlError  # noqa: E402
from uatorchrl.evaluation.rollout import EvaluationError, run_episodes  # noqa: E402

TASK = "PickCube-v1"
EXPERT, UNREACHABLE, STAY, DIE = 0, 7, 9, 11  # episode seeds

# The workers cannot import this test module: ship its classes by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class SeedScriptedPolicy(nn.Module):
    """A TensorDict policy whose outcome depends on the episode seed.

    Seeds in ``expert`` replay those keyframe actions; seeds in ``unreachable`` aim 4 cm inside
    the table with collision-aware planning (no plan: a planning failure per keyframe); other
    seeds stay at the current TCP pose. On ``raise_on`` the policy raises. (A lost actor is a
    lost node: the two-node test below removes one.)
    """

    def __init__(self, expert=None, unreachable=(), raise_on=None):
        super().__init__()
        self.expert = {int(k): v for k, v in (expert or {}).items()}
        self.unreachable = {int(s) for s in unreachable}
        self.raise_on = raise_on

    def forward(self, td):
        seed = int(td["episode_seed"].reshape(-1)[0])
        t = int(td["keyframe"].reshape(-1)[0])
        tcp = td["observation", "tcp_pose"].reshape(-1)
        if seed == self.raise_on:
            raise RuntimeError(f"policy failure on seed {seed}")
        if seed in self.expert and t < len(self.expert[seed]):
            action = self.expert[seed][t]
        elif seed in self.unreachable:
            action = torch.tensor([0.05, 0.0, -0.04, *tcp[3:].tolist(), 1.0, 0.0])
        else:
            action = torch.cat([tcp, torch.tensor([1.0, 1.0])])
        td.set("action", action.to(torch.float32).reshape(*td.batch_size, -1))
        return td


def _table(results):
    return {
        r["seed"]: (r["success"], r["keyframes"], r["planning_failures"], r["truncated"])
        for r in results
    }


def _digests(results):
    """Per seed, the hash of every executed action, reached TCP pose and rendered cloud."""
    return {r["seed"]: r["digest"] for r in results}


@pytest.fixture(scope="module")
def expert_actions(pickcube_env):
    assert pickcube_env.spec_task.env_id == TASK
    ep = record_expert_episode(pickcube_env, EXPERT)  # the session's env (tests/conftest.py)
    assert ep.success
    return torch.stack([k["action"] for k in ep.keyframes])


@pytest.fixture(scope="module")
def cluster(expert_actions):
    """The module's local two-CPU Ray instance, started the way a user's first evaluation starts
    it: ``run_episodes(backend="ray", ray_address=None)`` calls ``ray.init`` itself (shipping the
    package in the job's runtime_env). That first call plays the three seeds on two actors
    (every Ray actor is a fresh process that builds its own env and renders for the first time,
    ~17 CPU-seconds here, so the module starts as few as it can); yields its results and the
    episodes seen by ``on_episode``."""
    if ray.is_initialized():
        ray.shutdown()
    policy = SeedScriptedPolicy({EXPERT: expert_actions}, unreachable=[UNREACHABLE])
    seen = []
    first = run_episodes(
        TASK, policy, [EXPERT, UNREACHABLE, STAY], workers=2, max_keyframes=len(expert_actions),
        backend="ray", on_episode=seen.append,
        ray_init_kwargs={"num_cpus": 2, "include_dashboard": False},
    )  # fmt: skip
    yield first, seen
    ray.shutdown()


def _raylet_of(pid: int) -> int | None:
    """The raylet (one per Ray node) that ``pid`` descends from."""
    import psutil

    for p in psutil.Process(pid).parents():
        if "raylet" in p.name() or any("raylet" in a for a in p.cmdline()[:1]):
            return p.pid
    return None


@pytest.mark.sim
@pytest.mark.workers
def test_run_episodes_starts_its_own_local_instance(cluster):
    # the fixture's first run_episodes found Ray unconnected and connected it (ray_address=None):
    # a local instance of the CPUs asked for, the package shipped, the seeds played by two
    # actors, neither of them this process
    assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2
    shipped = ray.get_runtime_context().runtime_env.get("py_modules") or []
    assert len(shipped) == 1 and str(shipped[0]).endswith(".zip"), shipped  # uatorchrl, by value
    results, _ = cluster
    pids = {r["worker_pid"] for r in results}
    assert len(pids) == 2 and os.getpid() not in pids
    assert all(_raylet_of(p) is not None for p in pids)  # Ray workers, not local processes


@pytest.mark.sim
@pytest.mark.workers
def test_ray_gives_the_local_per_seed_outcomes(cluster, expert_actions):
    k = len(expert_actions)
    policy = SeedScriptedPolicy({EXPERT: expert_actions}, unreachable=[UNREACHABLE])
    seeds = [EXPERT, UNREACHABLE, STAY]
    local_res = run_episodes(TASK, policy, seeds, max_keyframes=k)
    local = _table(local_res)
    # three different outcomes, so a worker playing the wrong seed would show
    assert local == {
        EXPERT: (True, k, 0, False),
        UNREACHABLE: (False, k, k, True),
        STAY: (False, k, 0, True),
    }
    # two actors: whichever played which seed, the same episodes
    res, seen = cluster
    assert _table(res) == local
    # bit-identical episodes in other processes, whichever worker played which seed
    assert _digests(res) == _digests(local_res)
    assert len(res) == len(seeds) and seen == res
    assert all(r["task"] == TASK for r in res)


@pytest.mark.sim
@pytest.mark.workers
def test_a_policy_error_in_a_worker_raises(cluster):
    with pytest.raises(EvaluationError, match="RuntimeError: policy failure on seed 11") as info:
        run_episodes(
            TASK,
            SeedScriptedPolicy(raise_on=DIE),
            [STAY, DIE],
            max_keyframes=1,
            backend="ray",
        )
    assert info.value.missing == [DIE]


@pytest.mark.sim
@pytest.mark.workers
def test_an_env_that_cannot_be_built_remotely_raises(cluster):
    with pytest.raises(EvaluationError, match="could not start.*no_such_arg") as info:
        run_episodes(
            TASK,
            SeedScriptedPolicy(),
            [STAY, DIE],
            workers=1,  # one actor shows it (each costs a process start, ~8 CPU-s)
            backend="ray",
            env_kwargs={"no_such_arg": 1},  # raises inside the remote worker only
        )
    assert info.value.missing == [STAY, DIE]


def test_more_workers_than_cluster_cpus_is_refused(cluster):
    with pytest.raises(EvaluationError, match="need 3 CPUs but the Ray cluster has 2"):
        run_episodes(TASK, SeedScriptedPolicy(), [1, 2, 3], workers=3, backend="ray")


@pytest.mark.sim
def test_a_collector_that_stops_early_raises():
    # total_frames=1 ends the collector inside the first episode: no silent short table
    with pytest.raises(EvaluationError, match=r"stopped after 1 frames.*\[3\]"):
        run_episodes(
            TASK,
            SeedScriptedPolicy(),
            [3],
            max_keyframes=2,
            collector_kwargs={"total_frames": 1},
        )


def test_missing_ray_and_unknown_backend(monkeypatch):
    with pytest.raises(ConfigError, match="unknown backend 'dask'"):
        run_episodes(TASK, SeedScriptedPolicy(), [1], backend="dask")
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    for kw in ({"backend": "ray"}, {"collector_kwargs": {"backend": "ray"}}):  # old configs
        with pytest.raises(EvaluationError, match=r'pip install -e "\.\[ray\]"'):
            run_episodes(TASK, SeedScriptedPolicy(), [1], **kw)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.sim
@pytest.mark.workers
def test_the_user_guide_s_cluster_recipe_with_token_authentication(tmp_path):
    """`ray start --head` (token authentication on, as Ray 2.60 starts it), then `uatorchrl
    evaluate collector.backend=ray collector.ray_address=...` with RAY_AUTH_MODE=token: the
    episode equals the local one; without RAY_AUTH_MODE the error names the fix."""
    import json
    import subprocess

    import psutil

    bin_ = os.path.dirname(sys.executable)
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env["HOME"] = str(tmp_path)  # the head's token lands in tmp_path/.ray/auth_token
    before = {p.pid for p in psutil.process_iter()}
    args = ["checkpoint=checkpoints/policy.pt", "tasks=[PickCube-v1]", "episodes=1",
            "strategies=[greedy]", "collector.max_keyframes=1", "progress=false"]  # fmt: skip
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    token_env = {**env, "RAY_AUTH_MODE": "token"}
    import shutil
    import tempfile

    ray_tmp = tempfile.mkdtemp(prefix="r", dir="/tmp")  # short: Ray's socket paths must fit
    try:
        # the recipe's head: a token, then the head with token authentication
        gen = subprocess.run([os.path.join(bin_, "ray"), "get-auth-token", "--generate"],
                             env=token_env, capture_output=True, text=True, timeout=120)  # fmt: skip
        assert gen.returncode == 0 and (tmp_path / ".ray" / "auth_token").is_file(), gen.stderr
        # its own temp dir: the machine's default one would name this head as "the current
        # cluster" for every later ray.init() (it is gone by then)
        head = subprocess.run(
            [os.path.join(bin_, "ray"), "start", "--head", f"--port={port}", "--num-cpus=1",
             "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={ray_tmp}"],
            env=token_env, capture_output=True, text=True, timeout=120,
        )  # fmt: skip
        assert head.returncode == 0, head.stderr[-2000:]
        uat = os.path.join(bin_, "uatorchrl")
        remote = ["collector.backend=ray", f"collector.ray_address=127.0.0.1:{port}"]
        res = subprocess.run(
            [uat, "evaluate", *args, *remote, f"out={tmp_path / 'ray'}"],
            env=token_env, cwd=root, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr[-3000:]
        # Ray asks the refusing head 20 times, a second apart (RAY_NUM_REDIS_GET_RETRIES):
        # 2 tries give the same error 17 s sooner
        refused = subprocess.run(
            [uat, "evaluate", *args, *remote, f"out={tmp_path / 'refused'}"],
            env={**env, "RAY_NUM_REDIS_GET_RETRIES": "2"}, cwd=root, capture_output=True,
            text=True, timeout=300,
        )  # fmt: skip
        err = refused.stderr.strip().splitlines()
        assert refused.returncode == 2 and "export RAY_AUTH_MODE=token" in err[-1], err[-3:]
    finally:  # the head's processes, each naming its temp dir (gcs, raylet, agents; its
        # workers end with their raylet), not every new process with "ray" in its command
        # line: that also hits the other test process's Ray workers and any process whose
        # arguments carry a path through Ray's package
        for p in psutil.process_iter():
            if p.pid not in before:
                try:
                    if ray_tmp in " ".join(p.cmdline()):
                        p.kill()
                except psutil.Error:
                    pass
        shutil.rmtree(ray_tmp, ignore_errors=True)
        current = "/tmp/ray/ray_current_cluster"
        if os.path.isfile(current) and str(port) in open(current).read():
            os.remove(current)  # in case Ray wrote it there anyway
    # the reference episode, here: this process renders already (a subprocess would start
    # Python and its renderer again, ~17 CPU-seconds)
    from uatorchrl.cli import run
    from uatorchrl.evaluation.store import read_episodes

    here = [a.replace("checkpoints/", f"{root}/checkpoints/") for a in args]
    assert run("evaluate", [*here, f"out={tmp_path / 'local'}"]) == 0

    ray_rows, local_rows = read_episodes(tmp_path / "ray"), read_episodes(tmp_path / "local")
    assert [r["digest"] for r in ray_rows] == [r["digest"] for r in local_rows] and ray_rows
    assert json.dumps(ray_rows[0]["success"]) == json.dumps(local_rows[0]["success"])


@pytest.mark.sim
@pytest.mark.workers
def test_two_nodes_each_play_seeds_and_a_lost_node_stops_the_run():
    """A two-node cluster on one machine (``ray.cluster_utils.Cluster``, one CPU per node, a
    head without CPUs): the first batch's two episodes come from two actors on the two nodes
    (two worker PIDs, neither the driver's); the second node then goes down hard, which raises
    an EvaluationError naming every seed without a result; a rerun of those seeds on the node
    that is left completes them, nothing played twice. Runs last in this file: it takes the
    module's local instance down."""
    import time

    import psutil
    from ray.cluster_utils import Cluster

    ray.shutdown()
    seeds = [STAY + 100 * i for i in range(6)]
    started = time.time()
    # the head notices a lost node after 2 missed half-second health checks (default: ~30 s)
    health = {"health_check_initial_delay_ms": 0, "health_check_period_ms": 500,
              "health_check_failure_threshold": 2}  # fmt: skip
    c = Cluster(
        initialize_head=True,
        head_node_args={"num_cpus": 0, "include_dashboard": False, "_system_config": health},
    )
    try:
        nodes = [c.add_node(num_cpus=1) for _ in range(2)]
        raylet_of_node = [n.all_processes["raylet"][0].process.pid for n in nodes]
        raylets = set(raylet_of_node)
        seen, node_of = [], {}

        def remove_a_node(r):  # once both actors have played an episode, a node goes down
            seen.append(r)
            node_of[r["worker_pid"]] = _raylet_of(r["worker_pid"])  # while it lives
            if len(seen) == 2:
                c.remove_node(nodes[1], allow_graceful=False)

        with pytest.raises(EvaluationError, match="failed or was lost") as info:
            run_episodes(TASK, SeedScriptedPolicy(), seeds, workers=2, max_keyframes=1,
                         backend="ray", ray_address=c.address, on_episode=remove_a_node)  # fmt: skip
        pids = {r["worker_pid"] for r in seen}
        assert len(pids) == 2 and os.getpid() not in pids
        assert {node_of[p] for p in pids} == raylets  # one actor on each node
        missing = info.value.missing
        assert isinstance(info.value, UatorchrlError)  # the command line's one-line error
        assert info.value.task == TASK and missing
        assert sorted(missing + [r["seed"] for r in seen]) == seeds  # what finished stands
        assert f"[{', '.join(map(str, missing))}]" in str(info.value)

        # the rerun, on the node that is left: one actor plays every missing seed
        left = []
        rerun = run_episodes(TASK, SeedScriptedPolicy(), missing, max_keyframes=1, backend="ray",
                             on_episode=lambda r: left.append(_raylet_of(r["worker_pid"])))  # fmt: skip
        assert set(left) == {raylet_of_node[0]}
        assert sorted(r["seed"] for r in seen + rerun) == seeds  # every seed once
        for r in seen + rerun:  # the scripted policy's outcome, wherever it ran: stay put
            assert (r["success"], r["keyframes"], r["truncated"]) == (False, 1, True)
    finally:
        ray.shutdown()
        c.shutdown()
        current = "/tmp/ray/ray_current_cluster"
        if os.path.isfile(current) and os.path.getmtime(current) >= started:
            os.remove(current)  # a later ray.init() must not look for this cluster
    # no process of the cluster outlives it by more than a few seconds
    deadline = time.time() + 15
    while time.time() < deadline:
        left = [p for p in psutil.process_iter(["cmdline"])
                if any("raylet" in a or "gcs_server" in a for a in (p.info["cmdline"] or [])[:1])
                and p.create_time() >= started]  # fmt: skip
        if not left:
            break
        time.sleep(0.5)
    assert not left, [p.pid for p in left]
