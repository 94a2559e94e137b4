"""Tests of the PerceiverIO voxel actor and the offline instruction encoder."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig, param_count
from uatorchrl.modules.instruction import WordEmbeddingEncoder, split_words

HEADS = ("translation", "rotation", "gripper", "collision")

TINY = VoxelActorConfig(
    voxels=16,
    patch=4,
    feat_dim=8,
    n_latents=16,
    latent_dim=32,
    depth=1,
    heads=2,
    lang_dim=16,
    head_hidden=64,
)


def make_td(v: int, batch: tuple[int, ...], texts=None) -> TensorDict:
    td = TensorDict(
        {
            "voxel_grid": torch.rand(*batch, 10, v, v, v),
            ("observation", "proprio"): torch.rand(*batch, 4),
        },
        batch_size=list(batch),
    )
    td["language_instruction"] = texts if texts is not None else "pick up the red cube"
    return td


def shapes(td: TensorDict) -> dict[str, tuple[int, ...]]:
    return {h: tuple(td["logits", h].shape) for h in HEADS}


@pytest.mark.parametrize("batch", [(), (2,)])
def test_cpu_config_shapes(batch):
    torch.manual_seed(0)
    cfg = VoxelActorConfig.named("cpu")
    assert (cfg.voxels, cfg.patch, cfg.n_latents, cfg.latent_dim, cfg.depth, cfg.heads) == (
        48,
        4,
        256,
        128,
        4,
        4,
    )
    actor = VoxelActor.from_config(cfg)
    texts = ["pick up the red cube", "open the drawer"] if batch else None
    with torch.no_grad():
        out = actor(make_td(48, batch, texts))
    assert shapes(out) == {
        "translation": (*batch, 48, 48, 48),
        "rotation": (*batch, 3, 72),
        "gripper": (*batch, 2),
        "collision": (*batch, 2),
    }
    assert all(torch.isfinite(out["logits", h]).all() for h in HEADS)
    assert actor.param_count() == param_count(actor) > 0


def test_peract_config_on_meta():
    with torch.device("meta"):
        actor = VoxelActor.from_config(VoxelActorConfig.named("peract"))
        td = make_td(100, (2,), ["open the drawer", "push the cube"])
        out = actor(td)
    cfg = actor.config
    assert (cfg.voxels, cfg.patch, cfg.n_latents, cfg.latent_dim, cfg.depth, cfg.heads) == (
        100,
        5,
        2048,
        512,
        6,
        8,
    )
    assert cfg.decoder == "conv"
    assert actor.latents.shape == (2048, 512)
    assert actor.pos_embed.shape == (20**3, 128)
    assert shapes(out) == {
        "translation": (2, 100, 100, 100),
        "rotation": (2, 3, 72),
        "gripper": (2, 2),
        "collision": (2, 2),
    }
    assert 10_000_000 < actor.param_count() < 60_000_000


def test_named_unknown_lists_names():
    with pytest.raises(ValueError, match="cpu.*peract"):
        VoxelActorConfig.named("huge")


@pytest.mark.parametrize("decoder", ["linear", "conv"])
def test_training_overfits(decoder):
    torch.manual_seed(0)
    cfg = TINY.replace(decoder=decoder)
    actor = VoxelActor.from_config(cfg)
    v, r = cfg.voxels, cfg.rotation_bins
    td = make_td(v, (4,), ["pick up the red cube", "open the drawer", "push the cube", "stack"])
    g = torch.Generator().manual_seed(1)
    t_trans = torch.randint(0, v**3, (4,), generator=g)
    t_rot = torch.randint(0, r, (4, 3), generator=g)
    t_grip = torch.tensor([0, 1, 1, 0])
    t_coll = torch.tensor([1, 0, 1, 0])
    ce = torch.nn.functional.cross_entropy
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)

    def loss_fn() -> torch.Tensor:
        out = actor(td.clone())
        return (
            ce(out["logits", "translation"].flatten(1), t_trans)
            + ce(out["logits", "rotation"].reshape(-1, r), t_rot.reshape(-1))
            + ce(out["logits", "gripper"], t_grip)
            + ce(out["logits", "collision"], t_coll)
        )

    losses = []
    for _ in range(20):
        loss = loss_fn()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        final = loss_fn().item()
    assert losses[1] < losses[0]
    # measured over seeds: 14 -> ~4 (linear decoder, the translation head learns slowest)
    # and 14 -> ~0.01 (conv decoder) after 20 steps
    assert final < (0.5 if decoder == "linear" else 0.1) * losses[0], losses


def test_encoder_deterministic_oov_mask_cache():
    a = WordEmbeddingEncoder(dim=8, max_tokens=5, n_hash=7)
    b = WordEmbeddingEncoder(dim=8, max_tokens=5, n_hash=7)
    assert a.vocabulary == b.vocabulary == tuple(sorted(a.vocabulary))
    assert {"pick", "red", "cube"} <= set(a.vocabulary)
    texts = ["Pick up the RED cube, now!", "flurble the cube", ""]
    ids = a.token_ids(texts)
    assert torch.equal(ids, b.token_ids(texts))
    assert split_words(texts[0]) == ["pick", "up", "the", "red", "cube", "now"]
    assert ids.shape == (3, 5)  # truncated to max_tokens
    n_vocab = len(a.vocabulary)
    # in-vocabulary words get ids 1..n_vocab; the OOV word lands in a hash bucket
    assert (ids[0] >= 1).all() and (ids[0] <= n_vocab).all()
    oov = ids[1, 0].item()
    assert a.is_hashed(oov) and n_vocab < oov <= n_vocab + 7
    assert not a.is_hashed(ids[1, 2].item())
    assert ids[1, 1].item() == a.word_id("the")
    tokens, mask = a(texts)
    assert tokens.shape == (3, 5, 8) and mask.dtype == torch.bool
    assert mask.tolist() == [[True] * 5, [True] * 3 + [False] * 2, [False] * 5]
    assert torch.all(tokens[~mask] == 0)
    assert set(texts) <= set(a._cache)
    a._cache["flurble the cube"] = (1, 1, 1, 1, 1)  # a cached string is not re-tokenised
    assert a.token_ids(["flurble the cube"]).tolist() == [[1, 1, 1, 1, 1]]


def test_extra_vocabulary_and_custom_encoder():
    enc = WordEmbeddingEncoder(dim=4, extra_vocabulary=["flurble"])
    assert "flurble" in enc.vocabulary and not enc.is_hashed(enc.word_id("flurble"))

    class Const(torch.nn.Module):
        dim = 6

        def forward(self, texts):
            return torch.ones(len(texts), 3, 6), torch.ones(len(texts), 3, dtype=torch.bool)

    actor = VoxelActor.from_config(TINY, encoder=Const())
    out = actor(make_td(16, (3,)))
    assert shapes(out)["rotation"] == (3, 3, 72)


def test_grid_size_mismatch_error():
    actor = VoxelActor.from_config(TINY)
    with pytest.raises(ValueError, match=r"V = 16"):
        actor(make_td(8, (2,)))


def test_missing_key_error():
    actor = VoxelActor.from_config(TINY)
    td = make_td(16, (2,))
    del td["observation", "proprio"]
    with pytest.raises(KeyError, match="proprio"):
        actor(td)
    td = make_td(16, ())
    del td["language_instruction"]
    with pytest.raises(KeyError, match="language_instruction"):
        actor(td)


def test_wrong_number_of_instructions():
    actor = VoxelActor.from_config(TINY)
    with pytest.raises(ValueError, match="one string per batch element"):
        td = make_td(16, (3,))
        td.set_non_tensor("language_instruction", ["a", "b"])
        actor(td)


@pytest.mark.parametrize("decoder", ["conv", "linear"])
def test_channels_last_weights_compute_what_contiguous_weights_compute(decoder):
    # The actor keeps its Conv3d weights channels-last (a training-speed choice); the logits and
    # the gradients must be those of the plain contiguous layout, up to float summation order.
    cfg = VoxelActorConfig(**{**TINY.__dict__, "decoder": decoder})
    torch.manual_seed(0)
    fast = VoxelActor(cfg, encoder=WordEmbeddingEncoder(dim=16, max_tokens=8))
    conv_weights = [m.weight for m in fast.modules() if isinstance(m, torch.nn.Conv3d)]
    assert conv_weights and all(
        w.is_contiguous(memory_format=torch.channels_last_3d) for w in conv_weights
    )
    plain = VoxelActor(cfg, encoder=WordEmbeddingEncoder(dim=16, max_tokens=8))
    plain.load_state_dict(fast.state_dict())
    plain.to(memory_format=torch.contiguous_format)
    plain._feats_format = (
        torch.contiguous_format
    )  # and the V^3 features as the input conv made them
    assert all(m.weight.is_contiguous() for m in plain.modules() if isinstance(m, torch.nn.Conv3d))
    td = make_td(16, (2,))
    out_fast, out_plain = fast(td.clone()), plain(td.clone())
    for h in HEADS:
        torch.testing.assert_close(
            out_fast["logits", h], out_plain["logits", h], atol=1e-5, rtol=1e-4
        )
    sum(out_fast["logits", h].float().square().mean() for h in HEADS).backward()
    sum(out_plain["logits", h].float().square().mean() for h in HEADS).backward()
    grads = dict(plain.named_parameters())
    for name, p in fast.named_parameters():
        torch.testing.assert_close(p.grad, grads[name].grad, atol=1e-5, rtol=1e-3, msg=name)


@pytest.mark.parametrize("decoder", ["conv", "linear"])
def test_channels_last_features_are_a_layout_not_a_change_of_function(decoder):
    # The V^3 features are reordered to channels-last once, after the input conv, instead of by
    # each conv that reads them: the convs compute on the same reordered values either way, so
    # logits and gradients are bit-identical to the features left as the input conv made them.
    cfg = VoxelActorConfig(**{**TINY.__dict__, "decoder": decoder})
    torch.manual_seed(0)
    actors = [VoxelActor(cfg, encoder=WordEmbeddingEncoder(dim=16, max_tokens=8)) for _ in "ab"]
    actors[1].load_state_dict(actors[0].state_dict())
    actors[1]._feats_format = torch.contiguous_format
    td = make_td(16, (3,))
    outs, layouts = [], []
    for actor in actors:  # the patchify conv reads the features: which layout it was given
        actor.patchify.register_forward_hook(
            lambda m, i, o: layouts.append(i[0].is_contiguous(memory_format=torch.channels_last_3d))
        )
        out = actor(td.clone())
        sum(out["logits", h].float().square().mean() for h in HEADS).backward()
        outs.append(([out["logits", h] for h in HEADS], [p.grad for p in actor.parameters()]))
    assert layouts == [True, False]
    for a, b in zip(outs[0][0] + outs[0][1], outs[1][0] + outs[1][1]):
        assert torch.equal(a, b)
