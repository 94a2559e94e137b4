"""Tests of the temperature-scaling solver and the TemperatureScaler module.

References are independent of the Newton code: a float64 grid + golden-section search over
``log T`` of ``F.cross_entropy`` summed over heads, the known temperature the labels were drawn
at, and :mod:`uatorchrl.metrics` for the ECE/NLL figures.
"""

from __future__ import annotations

import json
import math
import warnings

import pytest
import torch
import torch.nn.functional as F
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import InteractionType, TensorDictModule, TensorDictSequential
from tensordict.nn.probabilistic import interaction_type

from uatorchrl.heads import HEADS, SUB_DISTRIBUTIONS, flatten_head
from uatorchrl.metrics import calibration_report
from uatorchrl.modules import temperature_fit as tf
from uatorchrl.modules.temperature import TemperatureScaler
from uatorchrl.modules.temperature_fit import (
    LogitCache,
    TemperatureFit,
    collect_logits,
    fit_temperature,
)

# ---------------------------------------------------------------------------------------------
# Independent reference and data helpers
# ---------------------------------------------------------------------------------------------


def ref_nll(logits, target, t: float, heads=None) -> float:
    """Mean over samples of the summed-over-heads CE of logits / t, in float64."""
    heads = heads or [h for h in HEADS if h in logits]
    total, n = 0.0, None
    for h in heads:
        rows, y = flatten_head(h, logits[h], target[h])
        total += float(F.cross_entropy(rows.double() / t, y, reduction="sum"))
        n = rows.shape[0] // SUB_DISTRIBUTIONS[h]
    return total / n


def ref_temperature(logits, target, heads=None, lo=0.02, hi=50.0) -> float:
    """argmin_T ref_nll: dense grid over log T, then golden section (unimodal in T)."""

    def f(u):
        return ref_nll(logits, target, math.exp(u), heads)

    grid = torch.linspace(math.log(lo), math.log(hi), 41).tolist()
    vals = [f(u) for u in grid]
    i = min(range(len(vals)), key=vals.__getitem__)
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    invphi = (math.sqrt(5) - 1) / 2
    c, d = b - invphi * (b - a), a + invphi * (b - a)
    fc, fd = f(c), f(d)
    while b - a > 1e-9:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = f(d)
    return math.exp((a + b) / 2)


def draw(logits: torch.Tensor, t0: float, g: torch.Generator) -> torch.Tensor:
    """Labels sampled from softmax(rows / t0), one per row (rows = last dim)."""
    p = torch.softmax(logits.double().reshape(-1, logits.shape[-1]) / t0, dim=-1)
    return torch.multinomial(p, 1, generator=g).reshape(logits.shape[:-1])


def four_heads(n: int, seed: int, t0=(2.0, 3.0, 1.5, 0.7), v: int = 8):
    """Heads of different shapes (translation v^3, rotation 3x72, gripper, collision)."""
    g = torch.Generator().manual_seed(seed)
    z = {
        "translation": 8 * torch.randn(n, v, v, v, generator=g),
        "rotation": 6 * torch.randn(n, 3, 72, generator=g),
        "gripper": 3 * torch.randn(n, 2, generator=g),
        "collision": 2 * torch.randn(n, 2, generator=g),
    }
    y = {
        "translation": draw(z["translation"].reshape(n, -1), t0[0], g),
        "rotation": draw(z["rotation"], t0[1], g),
        "gripper": draw(z["gripper"], t0[2], g),
        "collision": draw(z["collision"], t0[3], g),
    }
    return z, y


@pytest.fixture(autouse=True)
def _one_thread():
    """Run these tests single-threaded: on a shared 2-core CPU, 2-thread torch ops wait for a
    descheduled worker in every parallel region and get many times slower."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)


@pytest.fixture
def streamed(monkeypatch):
    """Force the float32 block-streaming path (the 10^6-class code path) on small problems."""
    monkeypatch.setattr(tf, "_SMALL", 0)
    monkeypatch.setattr(tf, "_BLOCK", 100)  # ragged column blocks (512 = 5 x 100 + 12) and
    # multi-row blocks for 72 / 2 classes


# ---------------------------------------------------------------------------------------------
# Solver: statistical recovery
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("t0", [0.5, 2.5, 6.0])
def test_recovers_known_temperature(t0):
    g = torch.Generator().manual_seed(int(t0 * 10))
    z = 4 * t0 * torch.randn(4096, 10, 10, 10, generator=g)
    y = draw(z.reshape(4096, -1), t0, g)
    fit = fit_temperature({"translation": z}, {"translation": y})
    assert fit.converged
    assert fit.temperature == pytest.approx(t0, rel=0.02)
    assert fit.n_samples == 4096 and fit.iterations < 20
    assert fit.nll_after <= fit.nll_before


@pytest.mark.parametrize("t0", [0.5, 2.5, 6.0])
def test_recovers_known_temperature_two_heads(t0):
    g = torch.Generator().manual_seed(7)
    z = {
        "translation": 4 * t0 * torch.randn(4096, 10, 10, 10, generator=g),
        "rotation": 4 * t0 * torch.randn(4096, 3, 72, generator=g),
    }
    y = {
        "translation": draw(z["translation"].reshape(4096, -1), t0, g),
        "rotation": draw(z["rotation"], t0, g),
    }
    fit = fit_temperature(z, y)
    assert fit.converged and fit.heads == ("translation", "rotation")
    assert fit.temperature == pytest.approx(t0, rel=0.02)


def test_overconfident_logits_give_t_above_one():
    g = torch.Generator().manual_seed(3)
    z = 10 * torch.randn(1024, 10, 10, 10, generator=g)
    y = draw(z.reshape(1024, -1), 3.0, g)  # the truth is 3x softer than the logits say
    fit = fit_temperature({"translation": z}, {"translation": y})
    assert fit.converged and fit.temperature > 1.5
    assert fit.ece_after["translation"] < fit.ece_before["translation"]


# ---------------------------------------------------------------------------------------------
# Solver: exactness against the brute-force reference
# ---------------------------------------------------------------------------------------------


def test_shared_mode_matches_bruteforce_reference():
    z, y = four_heads(300, seed=1)
    fit = fit_temperature(z, y)
    assert fit.converged and fit.heads == HEADS
    assert fit.temperature == pytest.approx(ref_temperature(z, y), rel=1e-4)
    assert fit.nll_before == pytest.approx(ref_nll(z, y, 1.0), rel=1e-9)
    assert fit.nll_after == pytest.approx(ref_nll(z, y, fit.temperature), rel=1e-9)
    for h in HEADS:
        assert fit.head_nll_after[h] == pytest.approx(ref_nll(z, y, fit.temperature, [h]), rel=1e-9)


def test_per_head_mode_matches_independent_references():
    z, y = four_heads(300, seed=2)
    fit = fit_temperature(z, y, per_head=True)
    assert fit.converged and fit.per_head and set(fit.temperature) == set(HEADS)
    for h in HEADS:
        assert fit.temperature[h] == pytest.approx(ref_temperature(z, y, [h]), rel=1e-4), h
    assert fit.nll_after == pytest.approx(
        sum(ref_nll(z, y, fit.temperature[h], [h]) for h in HEADS), rel=1e-9
    )


def test_streamed_float32_path_matches_reference(streamed):
    z, y = four_heads(200, seed=4)
    fit = fit_temperature(z, y)
    assert fit.converged
    assert fit.temperature == pytest.approx(ref_temperature(z, y), rel=1e-4)
    per = fit_temperature(z, y, per_head=True)
    for h in ("translation", "rotation"):
        assert per.temperature[h] == pytest.approx(ref_temperature(z, y, [h]), rel=1e-4), h


def test_peaked_heatmap_with_underflowing_tail_matches_reference(streamed):
    # Most of beta*(z - max) is far below -87, where float32 exp would underflow: the clamp must
    # not bias the result, and the tail mass must be counted (no truncation).
    g = torch.Generator().manual_seed(5)
    n, v = 64, 16
    idx = torch.stack(torch.meshgrid(*[torch.arange(v)] * 3, indexing="ij"), -1).float()
    centre = torch.randint(2, v - 2, (n, 3), generator=g).float()
    d2 = ((idx[None] - centre[:, None, None, None]) ** 2).sum(-1)
    z = 30 * torch.exp(-d2 / 4) - 150 + 3 * torch.randn(n, v, v, v, generator=g)
    y = draw(z.reshape(n, -1), 2.0, g)
    fit = fit_temperature({"translation": z}, {"translation": y})
    assert fit.converged
    assert fit.temperature == pytest.approx(
        ref_temperature({"translation": z}, {"translation": y}), rel=1e-4
    )


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 40),
    classes=st.integers(2, 60),
    scale=st.floats(0.05, 40.0),
    t0=st.floats(0.05, 20.0),
    seed=st.integers(0, 2**16),
    per_head=st.booleans(),
)
def test_random_problems_match_reference(n, classes, scale, t0, seed, per_head):
    g = torch.Generator().manual_seed(seed)
    z = {
        "rotation": scale * torch.randn(n, 3, classes, generator=g),
        "gripper": scale * torch.randn(n, 2, generator=g),
    }
    y = {"rotation": draw(z["rotation"], t0, g), "gripper": draw(z["gripper"], t0, g)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # optimum at a bound: checked below
        fit = fit_temperature(z, y, per_head=per_head, compute_ece=False)
    groups = [[h] for h in z] if per_head else [list(z)]
    for heads in groups:
        t = fit.temperature[heads[0]] if per_head else fit.temperature
        if any(math.isclose(t, b, rel_tol=1e-9) for b in tf._T_BOUNDS):
            # No interior optimum: reported as not converged, and the NLL decreases towards
            # the bound.
            assert not fit.converged
            inner = 2 * t if t < 1 else t / 2
            assert ref_nll(z, y, t, heads) <= ref_nll(z, y, inner, heads) + 1e-12
            continue
        assert fit.converged or per_head  # per-head: another head may sit at a bound
        assume(1e-3 < t < 1e3)
        t_ref = ref_temperature(z, y, heads, lo=1e-3, hi=1e3)
        # The reference's own precision is limited on a flat NLL: compare the loss first.
        assert ref_nll(z, y, t, heads) <= ref_nll(z, y, t_ref, heads) + 1e-12
        assert t == pytest.approx(t_ref, rel=1e-3)


def test_full_size_grid_uses_the_streamed_path_and_matches_reference():
    # 5 x 100^3 float32: above the small-head threshold, so the real block size and the float32
    # work buffers run, on a peaked heatmap whose tail underflows float32 exp at T ~ 1.
    g = torch.Generator().manual_seed(30)
    n, v = 5, 100
    assert n * v**3 > tf._SMALL
    ax = torch.arange(v, dtype=torch.float32)
    z = torch.empty(n, v, v, v)
    for i in range(n):
        c = torch.rand(3, generator=g) * (v - 1)
        gx, gy, gz = (torch.exp(-((ax - c[k]) ** 2) / 8) for k in range(3))
        z[i] = 40 * gx[:, None, None] * gy[None, :, None] * gz[None, None, :] - 60
    z += 2 * torch.randn(z.shape, generator=g)
    y = draw(z.reshape(n, -1), 4.0, g)
    fit = fit_temperature({"translation": z}, {"translation": y})
    assert fit.converged
    t_ref = ref_temperature({"translation": z}, {"translation": y}, lo=0.5, hi=30)
    assert fit.temperature == pytest.approx(t_ref, rel=1e-4)


def test_row_constant_changes_nothing():
    z, y = four_heads(200, seed=6)
    z = {h: v.double() for h, v in z.items()}
    g = torch.Generator().manual_seed(0)
    shifted = {}
    for h, v in z.items():
        batch = v.shape[: v.dim() - (3 if h == "translation" else 2 if h == "rotation" else 1)]
        tail = v.dim() - len(batch)
        c = 50 * torch.randn(
            *batch, *([3] if h == "rotation" else []), generator=g, dtype=torch.float64
        )
        shifted[h] = v + c.reshape(*c.shape, *([1] * (tail - (1 if h == "rotation" else 0))))
    a, b = fit_temperature(z, y), fit_temperature(shifted, y)
    assert b.temperature == pytest.approx(a.temperature, rel=1e-9)
    assert b.nll_after == pytest.approx(a.nll_after, rel=1e-9)


def test_row_constant_changes_nothing_on_streamed_path(streamed):
    # Logits on a 2^-10 grid in [-64, 64) and integer shifts: float32 represents both exactly,
    # so z - max z is bit-identical and so must be T.
    g = torch.Generator().manual_seed(8)
    z = torch.round(torch.randn(100, 8, 8, 8, generator=g).clamp(-6, 6) * 8 * 1024) / 1024
    y = draw(z.reshape(100, -1), 2.0, g)
    shift = torch.randint(-50, 50, (100, 1, 1, 1), generator=g).float()
    a = fit_temperature({"translation": z}, {"translation": y})
    b = fit_temperature({"translation": z + shift}, {"translation": y})
    assert b.temperature == pytest.approx(a.temperature, rel=1e-12)


def test_half_precision_cache_equals_upcast_fit(streamed):
    z, y = four_heads(100, seed=9)
    for dt in (torch.float16, torch.bfloat16):
        zh = dict(z, translation=z["translation"].to(dt))
        zf = dict(z, translation=zh["translation"].float())
        a, b = fit_temperature(zh, y), fit_temperature(zf, y)
        assert a.temperature == pytest.approx(b.temperature, rel=1e-12), dt


def test_init_temperature_does_not_change_the_answer():
    z, y = four_heads(200, seed=10)
    a = fit_temperature(z, y)
    b = fit_temperature(z, y, init_temperature=40.0)
    c = fit_temperature(z, y, init_temperature=0.05)
    assert b.temperature == pytest.approx(a.temperature, rel=1e-6)
    assert c.temperature == pytest.approx(a.temperature, rel=1e-6)
    assert b.nll_before == pytest.approx(a.nll_before, rel=1e-12)


def test_metrics_agree_with_calibration_report():
    z, y = four_heads(400, seed=11)
    fit = fit_temperature(z, y, n_bins=10)
    before = calibration_report(z, y, n_bins=10)
    after = calibration_report({h: v / fit.temperature for h, v in z.items()}, y, n_bins=10)
    assert set(fit.ece_before) == set(HEADS) | {"joint"}
    for k in list(HEADS) + ["joint"]:
        assert fit.ece_before[k] == pytest.approx(before[k].ece, abs=1e-6), k
        assert fit.ece_after[k] == pytest.approx(after[k].ece, abs=1e-6), k
    assert fit.nll_before == pytest.approx(before["joint"].nll, rel=1e-6)
    assert fit.nll_after == pytest.approx(after["joint"].nll, rel=1e-6)


def test_result_fields_and_dict():
    z, y = four_heads(50, seed=12)
    fit = fit_temperature(z, y, compute_ece=False)
    assert isinstance(fit, TemperatureFit) and fit.ece_before == {} and fit.seconds > 0
    d = fit.as_dict()
    assert json.loads(json.dumps(d))["temperature"] == fit.temperature
    assert "converged" in fit.message


def test_accepts_tensordict_inputs():
    z, y = four_heads(50, seed=13)
    tdz, tdy = TensorDict(z, batch_size=[50]), TensorDict(y, batch_size=[50])
    assert fit_temperature(tdz, tdy).temperature == pytest.approx(
        fit_temperature(z, y).temperature, rel=1e-12
    )


def test_translation_voxel_index_target():
    z, y = four_heads(100, seed=14)
    flat = y["translation"]
    vox = torch.stack((flat // 64, (flat // 8) % 8, flat % 8), -1)
    a = fit_temperature({"translation": z["translation"]}, {"translation": flat})
    b = fit_temperature({"translation": z["translation"]}, {"translation": vox})
    assert a.temperature == b.temperature


# ---------------------------------------------------------------------------------------------
# Solver: honest non-convergence and validation
# ---------------------------------------------------------------------------------------------


def test_separable_set_reports_not_converged():
    z = torch.tensor([[3.0, 0.0], [0.0, 3.0]])
    with pytest.warns(RuntimeWarning, match="separable"):
        fit = fit_temperature({"gripper": z}, {"gripper": torch.tensor([0, 1])})
    assert not fit.converged and fit.temperature == pytest.approx(tf._T_BOUNDS[0])


def test_anti_correlated_labels_report_not_converged():
    z = torch.tensor([[3.0, 0.0], [0.0, 3.0]])
    with pytest.warns(RuntimeWarning, match="upper bound"):
        fit = fit_temperature({"gripper": z}, {"gripper": torch.tensor([1, 0])})
    assert not fit.converged and fit.temperature == pytest.approx(tf._T_BOUNDS[1])


def test_max_iter_reports_not_converged():
    z, y = four_heads(100, seed=15)
    with pytest.warns(RuntimeWarning, match="max_iter"):
        fit = fit_temperature(z, y, max_iter=1)
    assert not fit.converged and fit.iterations == 1


def test_constant_logits_converge_at_one():
    fit = fit_temperature(
        {"gripper": torch.zeros(5, 2)}, {"gripper": torch.tensor([0, 1, 0, 1, 1])}
    )
    assert fit.converged and fit.temperature == 1.0


@pytest.mark.parametrize(
    ("logits", "target", "match"),
    [
        ({"gripper": torch.zeros(0, 2)}, {"gripper": torch.zeros(0, dtype=torch.long)}, "empty"),
        (
            {"translation": torch.tensor([[[[0.0, float("nan")]]]])},
            {"translation": torch.tensor([0])},
            "translation logits contain NaN or inf",
        ),
        (
            {"gripper": torch.tensor([[0.0, float("-inf")]])},
            {"gripper": torch.tensor([0])},
            "gripper logits contain NaN or inf",
        ),
        ({"gripper": torch.zeros(3, 2)}, {"gripper": torch.tensor([0, 1, 2])}, "out of range"),
        (
            {"gripper": torch.zeros(3, 2), "collision": torch.zeros(4, 2)},
            {
                "gripper": torch.zeros(3, dtype=torch.long),
                "collision": torch.zeros(4, dtype=torch.long),
            },
            "batch shape",
        ),
        (
            {"gripper": torch.zeros(3, 2)},
            {
                "gripper": torch.zeros(3, dtype=torch.long),
                "collision": torch.zeros(3, dtype=torch.long),
            },
            "logits has no entry",
        ),
        (
            {"gripper": torch.zeros(3, 2), "collision": torch.zeros(3, 2)},
            {"gripper": torch.zeros(3, dtype=torch.long)},
            "no target for head",
        ),
        ({"grip": torch.zeros(3, 2)}, {"grip": torch.zeros(3, dtype=torch.long)}, "unknown head"),
        (
            {"gripper": torch.zeros(3, 2, dtype=torch.long)},
            {"gripper": torch.zeros(3)},
            "floating-point",
        ),
        ({"gripper": torch.zeros(3, 2)}, {"gripper": torch.zeros(4, dtype=torch.long)}, "shaped"),
        ({}, {}, "no heads"),
        (torch.zeros(3, 2), {}, "mapping"),
    ],
)
def test_invalid_inputs_raise(logits, target, match):
    with pytest.raises(ValueError, match=match):
        fit_temperature(logits, target)


def test_invalid_options_raise():
    z, y = {"gripper": torch.zeros(3, 2)}, {"gripper": torch.zeros(3, dtype=torch.long)}
    with pytest.raises(ValueError, match="init_temperature"):
        fit_temperature(z, y, init_temperature=0.0)
    with pytest.raises(ValueError, match="rtol"):
        fit_temperature(z, y, rtol=float("nan"))
    with pytest.raises(ValueError, match="max_iter"):
        fit_temperature(z, y, max_iter=0)
    with pytest.raises(ValueError, match="requested but target"):
        fit_temperature(z, {}, heads=["gripper"])


# ---------------------------------------------------------------------------------------------
# collect_logits
# ---------------------------------------------------------------------------------------------


class _Recorder(torch.nn.Module):
    """Linear voxel 'actor' for 4^3 translation + gripper that records how it was run."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(5, 64 + 2)
        self.drop = torch.nn.Dropout(0.5)
        self.seen: list[tuple] = []

    def forward(self, obs):
        self.seen.append((self.training, interaction_type(), torch.is_grad_enabled()))
        out = self.lin(self.drop(obs))
        return out[..., :64].unflatten(-1, (4, 4, 4)), out[..., 64:]


def _actor():
    torch.manual_seed(0)
    rec = _Recorder()
    model = TensorDictModule(
        rec, in_keys=["obs"], out_keys=[("logits", "translation"), ("logits", "gripper")]
    )
    return rec, model


def _demos(n_demos=3, b=20, seed=0, voxel=False):
    g = torch.Generator().manual_seed(seed)
    demos = []
    for _ in range(n_demos):
        flat = torch.randint(0, 64, (b,), generator=g)
        tt = torch.stack((flat // 16, (flat // 4) % 4, flat % 4), -1) if voxel else flat
        demos.append(
            TensorDict(
                obs=torch.randn(b, 5, generator=g),
                target=TensorDict(
                    translation=tt, gripper=torch.randint(0, 2, (b,), generator=g), batch_size=[b]
                ),
                batch_size=[b],
            )
        )
    return demos


def test_collect_logits_runs_model_deterministically_and_restores_mode():
    rec, model = _actor()
    model.train()
    demos_used = _demos()
    cache = collect_logits(model, demos_used, heads=["translation", "gripper"])
    assert isinstance(cache, LogitCache) and cache.n_samples == 60
    assert cache.logits["translation"].shape == (60, 4, 4, 4) and cache.target["gripper"].shape == (
        60,
    )
    assert all(s == (False, InteractionType.DETERMINISTIC, False) for s in rec.seen)
    assert model.training  # restored
    assert all(("logits", "gripper") not in d.keys(True) for d in demos_used)  # not mutated
    # The cache equals applying the (eval-mode) network directly.
    demos = _demos()
    with torch.no_grad():
        ref = torch.cat([rec.lin(d["obs"]) for d in demos])
    torch.testing.assert_close(cache.logits["gripper"], ref[:, 64:])


def test_collect_logits_voxel_targets_unbatched_demos_and_half_storage():
    _, model = _actor()
    batched = _demos(voxel=True)
    unbatched = [d[i] for d in batched for i in range(d.shape[0])]
    a = collect_logits(model, batched, heads=["translation", "gripper"])
    b = collect_logits(
        model, unbatched, heads=["translation", "gripper"], translation_dtype=torch.float16
    )
    assert (
        b.logits["translation"].dtype == torch.float16
        and b.logits["gripper"].dtype == torch.float32
    )
    assert torch.equal(a.target["translation"], b.target["translation"])
    assert a.target["translation"].shape == (60,)  # voxel index -> flat
    assert b.nbytes < a.nbytes


def test_collect_logits_missing_keys():
    _, model = _actor()
    with pytest.raises(
        KeyError, match=r"\('logits', 'rotation'\) is missing: the model must write"
    ):
        collect_logits(model, _demos(), heads=["rotation"])
    demos = [d.exclude(("target", "gripper")) for d in _demos()]
    with pytest.raises(KeyError, match=r"\('target', 'gripper'\) is missing: each demo"):
        collect_logits(model, demos, heads=["gripper"])
    with pytest.raises(ValueError, match="demos is empty"):
        collect_logits(model, [], heads=["gripper"])


def test_collect_logits_half_overflow_is_reported():
    model = TensorDictModule(
        lambda x: x * 1e6, in_keys=["obs"], out_keys=[("logits", "translation")]
    )
    model = TensorDictSequential(model)
    td = TensorDict(
        obs=torch.ones(2, 2, 2, 2),
        target=TensorDict(translation=torch.zeros(2, dtype=torch.long), batch_size=[2]),
        batch_size=[2],
    )
    with pytest.raises(ValueError, match="overflow"):
        collect_logits(model, [td], heads=["translation"], translation_dtype=torch.float16)


# ---------------------------------------------------------------------------------------------
# TemperatureScaler: forward
# ---------------------------------------------------------------------------------------------


def _td(b=None, tasks=None):
    g = torch.Generator().manual_seed(0)
    shape = [] if b is None else [b]
    td = TensorDict(
        {
            ("logits", "translation"): torch.randn(*shape, 4, 4, 4, generator=g),
            ("logits", "rotation"): torch.randn(*shape, 3, 72, generator=g),
            ("logits", "gripper"): torch.randn(*shape, 2, generator=g),
            ("logits", "collision"): torch.randn(*shape, 2, generator=g),
        },
        batch_size=shape,
    )
    if tasks is not None:
        td["task"] = tasks
    return td


def test_forward_batched_mixed_tasks():
    scaler = TemperatureScaler(temperatures={"a": 2.0, "b": 4.0})
    td = _td(3, ["a", "b", "a"])
    ref = {h: td["logits", h].clone() for h in HEADS}
    out = scaler(td)
    t = torch.tensor([2.0, 4.0, 2.0])
    for h in HEADS:
        expect = ref[h] / t.reshape(3, *([1] * (ref[h].dim() - 1)))
        torch.testing.assert_close(out["scaled_logits", h], expect)
        torch.testing.assert_close(out["logits", h], ref[h])  # raw logits untouched


def test_forward_unbatched_and_stacked_tasks():
    scaler = TemperatureScaler(temperatures={"a": 2.0, "b": 4.0})
    one = _td(None, "b")
    out = scaler(one.clone())
    torch.testing.assert_close(out["scaled_logits", "rotation"], one["logits", "rotation"] / 4.0)
    stacked = torch.stack([_td(None, "a"), _td(None, "b")])
    assert isinstance(stacked.get("task"), NonTensorStack)
    out = scaler(stacked)
    torch.testing.assert_close(
        out["scaled_logits", "gripper"][1], stacked["logits", "gripper"][1] / 4.0
    )
    torch.testing.assert_close(
        out["scaled_logits", "gripper"][0], stacked["logits", "gripper"][0] / 2.0
    )
    # one name for a whole batch, and a 2-d batch of names
    out = scaler(_td(4, "a"))
    torch.testing.assert_close(
        out["scaled_logits", "collision"], _td(4)["logits", "collision"] / 2.0
    )
    td2 = _td(4, ["a", "b", "b", "a"]).reshape(2, 2)
    out = scaler(td2)
    torch.testing.assert_close(
        out["scaled_logits", "gripper"][0, 1], td2["logits", "gripper"][0, 1] / 4.0
    )


def test_forward_per_head_and_temperature_key():
    temps = {"a": {"translation": 2.0, "rotation": 3.0, "gripper": 0.5, "collision": 1.0}}
    scaler = TemperatureScaler(per_head=True, temperatures=temps, temperature_key="temperature")
    td = _td(2, "a")
    out = scaler(td.clone())
    for h, t in temps["a"].items():
        torch.testing.assert_close(out["scaled_logits", h], td["logits", h] / t)
    assert out["temperature"].shape == (2, 4)
    torch.testing.assert_close(
        out["temperature"][0], torch.tensor([2.0, 3.0, 0.5, 1.0], dtype=torch.float64)
    )
    shared = TemperatureScaler(temperatures={"a": 2.0, "b": 3.0}, temperature_key="temperature")
    assert shared(_td(2, ["a", "b"]))["temperature"].tolist() == pytest.approx([2.0, 3.0])
    assert shared(_td(None, "b"))["temperature"].shape == ()


def test_unknown_task_warns_once_and_uses_one():
    scaler = TemperatureScaler(temperatures={"a": 2.0})
    td = _td(2, ["a", "new_task"])
    with pytest.warns(UserWarning, match="'new_task' has no fitted temperature; using T = 1"):
        out = scaler(td)
    torch.testing.assert_close(out["scaled_logits", "gripper"][1], td["logits", "gripper"][1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scaler(_td(2, ["a", "new_task"]))  # no second warning


def test_unknown_task_strict_raises():
    scaler = TemperatureScaler(temperatures={"a": 2.0}, strict=True)
    with pytest.raises(KeyError, match="'zzz' has no temperature"):
        scaler(_td(2, ["a", "zzz"]))


def test_forward_errors():
    scaler = TemperatureScaler(temperatures={"a": 2.0})
    with pytest.raises(KeyError, match="no task name under 'task'"):
        scaler(_td(2))
    with pytest.raises(ValueError, match="one string per batch element"):
        scaler(_td(2).set_non_tensor("task", ["a", "a", "a"]))
    td = _td(2, "a").exclude(("logits", "rotation"))
    with pytest.raises(KeyError, match="no rotation logits"):
        scaler(td)


def test_custom_keys_and_sequential():
    scaler = TemperatureScaler(
        heads=["gripper"],
        temperatures={"a": 2.0},
        in_keys=[("policy", "gripper_logits")],
        out_keys=["calibrated"],
        task_key=("info", "task"),
    )
    assert scaler.in_keys == [("policy", "gripper_logits"), ("info", "task")]
    assert scaler.out_keys == ["calibrated"]
    td = TensorDict(
        {("policy", "gripper_logits"): torch.tensor([[4.0, 2.0]]), ("info", "task"): "a"},
        batch_size=[1],
    )
    assert TensorDictSequential(scaler)(td)["calibrated"].tolist() == [[2.0, 1.0]]
    with pytest.raises(ValueError, match="one key per head"):
        TemperatureScaler(heads=["gripper"], in_keys=["x", "y"])
    with pytest.raises(ValueError, match="unknown head"):
        TemperatureScaler(heads=["grip"])


# ---------------------------------------------------------------------------------------------
# TemperatureScaler: temperatures and state
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), True, "2"])
def test_set_temperature_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="must be a finite number > 0"):
        TemperatureScaler().set_temperature("a", bad)


def test_set_temperature_modes():
    shared = TemperatureScaler()
    with pytest.raises(ValueError, match="construct it with per_head=True"):
        shared.set_temperature("a", {"gripper": 2.0})
    with pytest.raises(ValueError, match="non-empty string"):
        shared.set_temperature("", 2.0)
    shared.set_temperature("a", 2.0)
    shared.set_temperature("a", 3.0)  # replace
    assert shared.tasks == ("a",) and shared.temperature("a") == pytest.approx(3.0, rel=1e-15)
    per = TemperatureScaler(heads=["gripper", "collision"], per_head=True)
    per.set_temperature("a", 2.0)  # one float for every head
    assert per.temperature("a") == pytest.approx({"gripper": 2.0, "collision": 2.0})
    with pytest.raises(ValueError, match=r"missing: \['collision'\]"):
        per.set_temperature("b", {"gripper": 2.0})
    with pytest.raises(ValueError, match=r"unknown: \['rotation'\]"):
        per.set_temperature("b", {"gripper": 2.0, "collision": 1.0, "rotation": 1.0})
    with pytest.raises(ValueError, match="head 'collision'"):
        per.set_temperature("b", {"gripper": 2.0, "collision": -1.0})
    with pytest.raises(KeyError, match="'b' has no temperature"):
        per.temperature("b")


def test_state_dict_round_trip_into_fresh_module():
    scaler = TemperatureScaler(per_head=True)
    z, y = four_heads(100, seed=20)
    scaler.fit("push", z, y)
    scaler.set_temperature("pull", 2.0)
    fresh = TemperatureScaler(per_head=True)
    fresh.load_state_dict(scaler.state_dict())
    assert fresh.tasks == ("push", "pull")
    assert fresh.temperature("push") == scaler.temperature("push")
    assert fresh.fits == scaler.fits and "push" in fresh.fits
    td = _td(2, ["push", "pull"])
    torch.testing.assert_close(
        fresh(td.clone())["scaled_logits", "rotation"],
        scaler(td.clone())["scaled_logits", "rotation"],
    )
    other = TemperatureScaler(per_head=True, heads=["gripper"], temperatures={"keep": 2.0})
    with pytest.raises(ValueError, match="construct a matching TemperatureScaler"):
        other.load_state_dict(scaler.state_dict())
    assert other.tasks == ("keep",) and other.log_temperature.shape == (1, 1)  # untouched
    shared = TemperatureScaler(temperatures={"keep": 2.0})
    with pytest.raises(ValueError, match="construct a matching TemperatureScaler"):
        shared.load_state_dict(scaler.state_dict())
    shrunk = TemperatureScaler(per_head=True, temperatures={"x": 1.0, "y": 1.0, "z": 1.0})
    shrunk.load_state_dict(scaler.state_dict())
    assert shrunk.tasks == ("push", "pull")


def test_num_threads_is_restored():
    z, y = four_heads(50, seed=23)
    before = torch.get_num_threads()
    a = fit_temperature(z, y)  # default: 1 thread during the fit
    assert torch.get_num_threads() == before
    b = fit_temperature(z, y, num_threads=None)
    assert a.temperature == pytest.approx(b.temperature, rel=1e-12)
    with pytest.raises(ValueError, match="num_threads"):
        fit_temperature(z, y, num_threads=0)


def test_save_load_round_trip(tmp_path):
    scaler = TemperatureScaler()
    z, y = four_heads(100, seed=21)
    report = scaler.fit("push", z, y)
    scaler.set_temperature("pull", 2.0)
    path = scaler.save(tmp_path / "t.json")
    doc = json.loads(path.read_text())
    assert doc["format"] == "uatorchrl-temperatures" and doc["version"] == 1
    assert doc["heads"] == list(HEADS) and doc["per_head"] is False
    assert set(doc["fits"]) == {"push"} and doc["fits"]["push"]["converged"] is True
    assert set(doc["fits"]["push"]) == {
        "converged",
        "nll_before",
        "nll_after",
        "ece_before",
        "ece_after",
        "n_samples",
    }
    loaded = TemperatureScaler.load(path, strict=True)
    assert loaded.strict and loaded.tasks == ("push", "pull")
    assert loaded.temperature("push") == pytest.approx(report.temperature, rel=1e-14)
    assert loaded.fits == scaler.fits
    per = TemperatureScaler(
        heads=["gripper", "collision"],
        per_head=True,
        temperatures={"a": {"gripper": 2.0, "collision": 3.0}},
    )
    back = TemperatureScaler.load(per.save(tmp_path / "p.json"))
    assert back.per_head and back.temperature("a") == pytest.approx(
        {"gripper": 2.0, "collision": 3.0}
    )


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({"format": "other", "version": 1}, "not a temperature file"),
        (
            {"format": "uatorchrl-temperatures", "version": 2, "heads": ["gripper"]},
            "unsupported version",
        ),
        (
            {
                "format": "uatorchrl-temperatures",
                "version": 1,
                "heads": ["grip"],
                "per_head": False,
                "temperatures": {},
            },
            "unknown head",
        ),
        (
            {
                "format": "uatorchrl-temperatures",
                "version": 1,
                "heads": ["gripper"],
                "per_head": "no",
                "temperatures": {},
            },
            "per_head",
        ),
        (
            {
                "format": "uatorchrl-temperatures",
                "version": 1,
                "heads": ["gripper"],
                "per_head": False,
                "temperatures": {"a": 0},
            },
            "finite number > 0",
        ),
        (
            {
                "format": "uatorchrl-temperatures",
                "version": 1,
                "heads": ["gripper"],
                "per_head": False,
                "temperatures": [1],
            },
            "'temperatures' must be",
        ),
        (
            {
                "format": "uatorchrl-temperatures",
                "version": 1,
                "heads": ["gripper"],
                "per_head": True,
                "temperatures": {"a": {"collision": 1.0}},
            },
            "unknown",
        ),
        (
            {
                "format": "uatorchrl-temperatures",
                "version": 1,
                "heads": ["gripper"],
                "per_head": False,
                "temperatures": {},
                "fits": {"a": {}},
            },
            "has no temperature",
        ),
    ],
)
def test_load_rejects_malformed_files(tmp_path, doc, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match):
        TemperatureScaler.load(path)


def test_load_rejects_non_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not a JSON temperature file"):
        TemperatureScaler.load(path)


# ---------------------------------------------------------------------------------------------
# TemperatureScaler: fitting
# ---------------------------------------------------------------------------------------------


def test_fit_stores_temperature_and_report():
    z, y = four_heads(300, seed=22)
    scaler = TemperatureScaler()
    report = scaler.fit("push", z, y)
    assert scaler.temperature("push") == pytest.approx(ref_temperature(z, y), rel=1e-4)
    assert scaler.fits["push"]["n_samples"] == 300
    sub = TemperatureScaler(heads=["translation", "gripper"])
    sub.fit("push", z, y)  # extra heads in the logits are ignored
    assert sub.temperature("push") == pytest.approx(
        ref_temperature(z, y, ["translation", "gripper"]), rel=1e-4
    )
    per = TemperatureScaler(per_head=True)
    with pytest.raises(ValueError, match=r"missing \['rotation'\]"):
        per.fit("push", {h: v for h, v in z.items() if h != "rotation"}, y)
    with pytest.raises(ValueError, match="set by the scaler"):
        scaler.fit("push", z, y, per_head=True)
    assert report.converged


def test_fit_model_with_a_linear_actor():
    rec, model = _actor()
    with torch.no_grad():  # sharpen the actor so that its labels carry information about T
        rec.lin.weight.mul_(8)
        rec.lin.bias.mul_(8)
    demos = _demos(n_demos=4, b=50)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # labels drawn at T0 = 2 from the actor's own (eval-mode) logits
        for d in demos:
            out = rec.lin(d["obs"])
            d["target", "translation"] = draw(out[:, :64], 2.0, g)
            d["target", "gripper"] = draw(out[:, 64:], 2.0, g)
    scaler = TemperatureScaler(heads=["translation", "gripper"])
    report = scaler.fit_model("push", model, demos)
    with torch.no_grad():
        full = torch.cat([rec.lin(d["obs"]) for d in demos])
    logits_ref = {"translation": full[:, :64].reshape(-1, 4, 4, 4), "gripper": full[:, 64:]}
    target_ref = {h: torch.cat([d["target", h] for d in demos]) for h in ("translation", "gripper")}
    assert report.n_samples == 200 and report.converged
    assert scaler.temperature("push") == pytest.approx(
        ref_temperature(logits_ref, target_ref), rel=1e-4
    )
    assert scaler.temperature("push") == pytest.approx(2.0, rel=0.25)
    td = demos[0].clone()
    td["task"] = "push"
    out = scaler(model(td))
    torch.testing.assert_close(
        out["scaled_logits", "gripper"], out["logits", "gripper"] / scaler.temperature("push")
    )
