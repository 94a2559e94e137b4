"""A PerAct-style PerceiverIO voxel actor as a TensorDict module.

:class:`VoxelActor` follows PerAct (Shridhar et al. 2022; github peract/peract), smaller by default: a 1x1x1 conv lifts the
10 voxel channels to ``C``; a patchify ``Conv3d(kernel=stride=patch)`` gives ``(V/patch)^3``
tokens; the proprio vector is projected to ``C``, tiled and concatenated per token (token width
``2C``); a learned 3-D positional embedding is added; the instruction tokens are projected to
``2C`` and prepended. ``n_latents x latent_dim`` latents cross-attend once to the tokens, run
``depth`` pre-norm self-attention layers, and the voxel tokens cross-attend back to the latents.

Translation decoder (``VoxelActorConfig.decoder``):

* ``"linear"``: a per-token ``Linear(2C -> patch^3)`` "pixel-shuffled" back to
  ``V^3``, plus a skip from the 1x1x1 conv features through a 1x1x1 conv.
* ``"conv"`` (PerAct, and the ``"cpu"`` default): ``ConvTranspose3d`` back to ``V^3``,
  concatenated with the 1x1x1 conv features, then two 3x3x3 convs.

Rotation, gripper and collision logits come from an MLP on ``[max-pool, mean-pool]`` of the
output voxel tokens and the masked mean of the projected language tokens: ``3*R + 2 + 2``.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from uatorchrl.modules.actor import VoxelActor, VoxelActorConfig
    >>> cfg = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16,
    ...                        depth=1, heads=2, rotation_bins=12)
    >>> actor = VoxelActor.from_config(cfg)
    >>> td = TensorDict({"voxel_grid": torch.rand(10, 8, 8, 8),
    ...                  ("observation", "proprio"): torch.rand(4),
    ...                  "language_instruction": "pick up the red cube"})
    >>> out = actor(td)
    >>> out["logits", "translation"].shape, out["logits", "rotation"].shape
    (torch.Size([8, 8, 8]), torch.Size([3, 12]))
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from uatorchrl.heads import LOGITS_KEY
from uatorchrl.modules.instruction import WordEmbeddingEncoder

__all__ = ["VoxelActor", "VoxelActorConfig", "param_count"]


def param_count(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (works on the meta device too)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


@dataclass(frozen=True)
class VoxelActorConfig:
    """Sizes of a :class:`VoxelActor`.

    Named configurations (:meth:`named`):

    * ``"cpu"`` (default): ``V = 48``, patch 4 (``12^3 = 1728`` tokens), ``C = 32`` (token
      width 64), 256 x 128 latents, depth 4, 4 heads, ``decoder="conv"``; 1.27 M parameters.
      On CPU the full-resolution 3x3x3 convs of the decoder dominate a training step
      (``python benchmarks/actor.py``): ``"linear"`` (1.09 M) steps ~2.4x faster, but measured side by side on the
      six-task demos (2-core CPU, 1 thread each, bf16, batch 8) ``"conv"`` had the lower
      held-out translation error and loss at equal wall time (11.4 cm / 12.8 at step 150 vs
      ``"linear"`` 14.7 cm / 15.3 at step 300), so it is the default.
    * ``"peract"``: PerAct's sizes: ``V = 100``, patch 5 (``20^3`` tokens), ``C = 64``,
      2048 x 512 latents, depth 6, 8 heads, ``decoder="conv"``, a 77-token 512-wide default
      encoder (CLIP's shape); 26.2 M parameters. A GPU model (a batch-8 training step
      of a model this size took ~71 s on a 2-core x86_64 CPU VM).

    Args:
        voxels: grid size ``V`` per axis; must be a multiple of ``patch``.
        patch: patchify kernel / stride.
        in_channels: voxel channels (10: xyz, rgb, index, occupancy).
        proprio_dim: length of ``("observation", "proprio")``.
        feat_dim: ``C``, the 1x1x1 conv width; tokens are ``2C`` wide (voxel + proprio).
        n_latents: number of Perceiver latents.
        latent_dim: latent width.
        depth: self-attention layers on the latents.
        heads: attention heads of the self-attention layers (cross-attentions use ``cross_heads``).
        cross_heads: heads of the two cross-attentions (PerAct: 1).
        decoder: ``"linear"`` or ``"conv"``.
        rotation_bins: ``R`` bins per euler axis (72 = 5 degrees).
        lang_dim: width of the default instruction encoder (ignored for a custom encoder).
        max_tokens: instruction length of the default encoder.
        mlp_ratio: feed-forward width / model width in the attention blocks.
        head_hidden: hidden width of the rotation / gripper / collision MLP.
        dropout: dropout of the attention blocks.

    Examples:
        >>> VoxelActorConfig.named("cpu").voxels
        48
        >>> VoxelActorConfig.named("peract").decoder
        'conv'
    """

    voxels: int = 48
    patch: int = 4
    in_channels: int = 10
    proprio_dim: int = 4
    feat_dim: int = 32
    n_latents: int = 256
    latent_dim: int = 128
    depth: int = 4
    heads: int = 4
    cross_heads: int = 1
    decoder: str = "conv"
    rotation_bins: int = 72
    lang_dim: int = 64
    max_tokens: int = 16
    mlp_ratio: int = 2
    head_hidden: int = 256
    dropout: float = 0.0

    NAMES = ("cpu", "peract")

    def __post_init__(self) -> None:
        if self.voxels % self.patch:
            raise ValueError(f"voxels ({self.voxels}) must be a multiple of patch ({self.patch})")
        if self.decoder not in ("linear", "conv"):
            raise ValueError(f"decoder must be 'linear' or 'conv', got {self.decoder!r}")
        if self.latent_dim % self.heads:
            raise ValueError(
                f"latent_dim ({self.latent_dim}) must be divisible by heads ({self.heads})"
            )

    @classmethod
    def named(cls, name: str, **overrides: Any) -> VoxelActorConfig:
        """A named configuration (``"cpu"`` or ``"peract"``), optionally with fields overridden."""
        presets: dict[str, dict[str, Any]] = {
            "cpu": {},
            "peract": dict(
                voxels=100,
                patch=5,
                feat_dim=64,
                n_latents=2048,
                latent_dim=512,
                depth=6,
                heads=8,
                decoder="conv",
                lang_dim=512,
                max_tokens=77,
                mlp_ratio=4,
                head_hidden=256,
            ),
        }
        if name not in presets:
            raise ValueError(f"unknown VoxelActorConfig name {name!r}; the names are {cls.NAMES}")
        return cls(**{**presets[name], **overrides})

    def replace(self, **changes: Any) -> VoxelActorConfig:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


class _CrossAttention(nn.Module):
    """Pre-norm cross-attention (queries <- context) with a residual feed-forward."""

    def __init__(self, q_dim: int, kv_dim: int, heads: int, mlp_ratio: int, dropout: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(q_dim)
        self.norm_kv = nn.LayerNorm(kv_dim)
        self.attn = nn.MultiheadAttention(
            q_dim, heads, dropout=dropout, kdim=kv_dim, vdim=kv_dim, batch_first=True
        )
        self.norm_ff = nn.LayerNorm(q_dim)
        self.ff = nn.Sequential(
            nn.Linear(q_dim, mlp_ratio * q_dim), nn.GELU(), nn.Linear(mlp_ratio * q_dim, q_dim)
        )

    def forward(
        self, q: torch.Tensor, kv: torch.Tensor, pad_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        kv = self.norm_kv(kv)
        q = q + self.attn(self.norm_q(q), kv, kv, key_padding_mask=pad_mask, need_weights=False)[0]
        return q + self.ff(self.norm_ff(q))


class VoxelActor(TensorDictModuleBase):
    """PerceiverIO voxel actor: voxel grid + proprio + instruction -> the four heads' logits.

    Reads ``"voxel_grid"`` ``[*B, 10, V, V, V]``, ``("observation", "proprio")`` ``[*B, 4]`` and
    ``"language_instruction"`` (a ``str`` for the whole batch, or a ``NonTensorStack`` / list of
    one string per batch element); writes ``("logits", "translation")`` ``[*B, V, V, V]``,
    ``("logits", "rotation")`` ``[*B, 3, R]``, ``("logits", "gripper")`` ``[*B, 2]`` and
    ``("logits", "collision")`` ``[*B, 2]`` (raw logits). ``*B`` is ``[]`` or any batch shape.

    Args:
        config: the sizes (default ``VoxelActorConfig.named("cpu")``).
        encoder: an instruction encoder (``forward(list[str]) -> (tokens [B, L, dim], mask
            [B, L] bool)`` with a ``dim`` attribute); default a
            :class:`~uatorchrl.modules.instruction.WordEmbeddingEncoder` of width
            ``config.lang_dim`` (offline, trained with the actor).
        grid_key, proprio_key, instruction_key: input keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = VoxelActorConfig(voxels=8, patch=4, feat_dim=8, n_latents=4, latent_dim=16,
        ...                        depth=1, heads=2, decoder="conv")
        >>> actor = VoxelActor(cfg)
        >>> td = TensorDict({"voxel_grid": torch.rand(2, 10, 8, 8, 8),
        ...                  ("observation", "proprio"): torch.rand(2, 4)}, batch_size=[2])
        >>> td["language_instruction"] = ["open the drawer", "push the cube"]
        >>> out = actor(td)
        >>> [tuple(out["logits", h].shape) for h in ("translation", "rotation", "gripper", "collision")]
        [(2, 8, 8, 8), (2, 3, 72), (2, 2), (2, 2)]
    """

    HEADS_OUT = ("translation", "rotation", "gripper", "collision")

    def __init__(
        self,
        config: VoxelActorConfig | None = None,
        encoder: nn.Module | None = None,
        grid_key: NestedKey = "voxel_grid",
        proprio_key: NestedKey = ("observation", "proprio"),
        instruction_key: NestedKey = "language_instruction",
    ) -> None:
        super().__init__()
        cfg = config if config is not None else VoxelActorConfig.named("cpu")
        self.config = cfg
        self.in_keys = [grid_key, proprio_key, instruction_key]
        self.out_keys = [(LOGITS_KEY, h) for h in self.HEADS_OUT]
        if encoder is None:
            encoder = WordEmbeddingEncoder(dim=cfg.lang_dim, max_tokens=cfg.max_tokens)
        if not hasattr(encoder, "dim"):
            raise TypeError("the instruction encoder needs a `dim` attribute (its token width)")
        self.encoder = encoder

        c, d, p = cfg.feat_dim, 2 * cfg.feat_dim, cfg.patch
        self.n_side = cfg.voxels // p
        n_tokens = self.n_side**3
        self.input_conv = nn.Sequential(nn.Conv3d(cfg.in_channels, c, 1), nn.GELU())
        self.patchify = nn.Sequential(nn.Conv3d(c, c, kernel_size=p, stride=p), nn.GELU())
        self.proprio = nn.Sequential(nn.Linear(cfg.proprio_dim, c), nn.GELU())
        self.pos_embed = nn.Parameter(torch.randn(n_tokens, d) * 0.02)
        self.lang_proj = nn.Linear(int(encoder.dim), d)
        self.latents = nn.Parameter(torch.randn(cfg.n_latents, cfg.latent_dim) * 0.02)
        self.cross_in = _CrossAttention(
            cfg.latent_dim, d, cfg.cross_heads, cfg.mlp_ratio, cfg.dropout
        )
        layer = nn.TransformerEncoderLayer(
            cfg.latent_dim,
            cfg.heads,
            dim_feedforward=cfg.mlp_ratio * cfg.latent_dim,
            dropout=cfg.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.self_attn = (
            nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
            if cfg.depth > 0
            else nn.Identity()
        )
        self.cross_out = _CrossAttention(
            d, cfg.latent_dim, cfg.cross_heads, cfg.mlp_ratio, cfg.dropout
        )
        self.out_norm = nn.LayerNorm(d)
        if cfg.decoder == "linear":
            self.decode_tokens = nn.Linear(d, p**3)
            self.skip = nn.Conv3d(c, 1, 1)
        else:
            self.upsample = nn.ConvTranspose3d(d, c, kernel_size=p, stride=p)
            self.refine = nn.Sequential(
                nn.Conv3d(2 * c, c, 3, padding=1), nn.GELU(), nn.Conv3d(c, 1, 3, padding=1)
            )
        r = cfg.rotation_bins
        self.head_mlp = nn.Sequential(
            nn.Linear(3 * d, cfg.head_hidden),
            nn.GELU(),
            nn.Linear(cfg.head_hidden, cfg.head_hidden),
            nn.GELU(),
            nn.Linear(cfg.head_hidden, 3 * r + 4),
        )
        # Conv3d weights channels-last: oneDNN then runs the V^3 convs without reordering to
        # and from its blocked layout; measured side by side (benchmarks/actor.py, "cpu" config,
        # batch 8, bf16, 1 thread) a training step took 1.6x less time than with contiguous
        # weights. The activations follow the weights' layout.
        self.to(memory_format=torch.channels_last_3d)
        # The V^3 features leave the 10-channel input conv (PyTorch's own kernel) contiguous;
        # the patchify conv and the decoder's concat + 3x3x3 conv then each reorder them, and
        # their gradients, to channels-last. Reordered once here instead: a float32 training
        # step 1.20x faster and a decision 1.26x ("cpu" config, batch 8, 2 threads, AMD EPYC
        # AVX2 VM, 2026-12-24; `python benchmarks/actor.py --feats-layouts`), logits and
        # gradients bit-identical.
        self._feats_format = torch.channels_last_3d

    @classmethod
    def from_config(
        cls, config: VoxelActorConfig | str | None = None, encoder: nn.Module | None = None, **kw
    ) -> VoxelActor:
        """Build an actor from a config (or a configuration name, see :meth:`VoxelActorConfig.named`)."""
        if isinstance(config, str):
            config = VoxelActorConfig.named(config)
        return cls(config, encoder=encoder, **kw)

    def param_count(self, trainable_only: bool = False) -> int:
        """Number of parameters (the encoder's included)."""
        return param_count(self, trainable_only)

    # ------------------------------------------------------------------ inputs
    def _read_instructions(self, raw: Any, batch: tuple[int, ...], n: int) -> list[str]:
        if isinstance(raw, NonTensorStack):
            raw = raw.tolist()
        elif isinstance(raw, NonTensorData):
            raw = raw.data
        if isinstance(raw, str):
            return [raw] * n
        flat: list[Any] = []

        def walk(x: Any) -> None:
            if isinstance(x, (list, tuple)):
                for y in x:
                    walk(y)
            else:
                flat.append(x)

        walk(raw)
        if len(flat) == n and all(isinstance(s, str) for s in flat):
            return flat
        if len(flat) == 1 and isinstance(flat[0], str):
            return flat * n
        raise ValueError(
            f"{self.in_keys[2]!r} must be a string or one string per batch element (batch size "
            f"{list(batch)}), got {type(raw).__name__} with {len(flat)} item(s)"
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute the four heads' logits and write them into ``tensordict``."""
        keys = tensordict.keys(include_nested=True, leaves_only=False)
        missing = [k for k in self.in_keys if k not in keys]
        if missing:
            raise KeyError(
                f"VoxelActor is missing input key(s) {missing}; it reads {self.in_keys} "
                "(voxel grid [*B, 10, V, V, V], proprio [*B, 4], instruction string(s))"
            )
        grid = tensordict.get(self.in_keys[0])
        proprio = tensordict.get(self.in_keys[1])
        cfg = self.config
        v = cfg.voxels
        if grid.ndim < 4 or tuple(grid.shape[-4:]) != (cfg.in_channels, v, v, v):
            raise ValueError(
                f"{self.in_keys[0]!r} has shape {list(grid.shape)}; this actor expects "
                f"[*B, {cfg.in_channels}, {v}, {v}, {v}] (V = {v}; build the Voxelizer with "
                f"voxels={v} or use a config with voxels={grid.shape[-1]})"
            )
        batch = tuple(grid.shape[:-4])
        if tuple(proprio.shape) != batch + (cfg.proprio_dim,):
            raise ValueError(
                f"{self.in_keys[1]!r} has shape {list(proprio.shape)}; expected "
                f"{list(batch) + [cfg.proprio_dim]} (the grid's batch dims + proprio_dim)"
            )
        n = 1
        for s in batch:
            n *= s
        texts = self._read_instructions(tensordict.get(self.in_keys[2]), batch, n)
        out = self._forward_tensors(
            grid.reshape(n, *grid.shape[-4:]), proprio.reshape(n, -1), texts
        )
        for key, value in zip(self.out_keys, out):
            tensordict.set(key, value.reshape(*batch, *value.shape[1:]))
        return tensordict

    # ------------------------------------------------------------------ network
    def _forward_tensors(
        self, grid: torch.Tensor, proprio: torch.Tensor, texts: Sequence[str]
    ) -> tuple[torch.Tensor, ...]:
        cfg = self.config
        b, s, p, v = grid.shape[0], self.n_side, cfg.patch, cfg.voxels
        dtype = self.pos_embed.dtype
        feats = self.input_conv(grid.to(dtype))  # [b, C, V, V, V]
        feats = feats.contiguous(memory_format=self._feats_format)
        x = self.patchify(feats).flatten(2).transpose(1, 2)  # [b, s^3, C]
        prop = self.proprio(proprio.to(dtype)).unsqueeze(1).expand(-1, x.shape[1], -1)
        x = torch.cat([x, prop], dim=-1) + self.pos_embed  # [b, N, 2C]

        lang, lang_mask = self.encoder(list(texts))
        lang = self.lang_proj(lang.to(dtype))  # [b, L, 2C]
        lang_mask = lang_mask.to(torch.bool)
        context = torch.cat([lang, x], dim=1)
        pad = torch.cat([~lang_mask, lang_mask.new_zeros(b, x.shape[1])], dim=1)

        lat = self.latents.unsqueeze(0).expand(b, -1, -1)
        lat = self.cross_in(lat, context, pad)
        lat = self.self_attn(lat)
        y = self.out_norm(self.cross_out(x, lat))  # [b, N, 2C]

        if cfg.decoder == "linear":
            t = self.decode_tokens(y).reshape(b, s, s, s, p, p, p)
            t = t.permute(0, 1, 4, 2, 5, 3, 6).reshape(b, v, v, v)  # pixel shuffle
            trans = t + self.skip(feats)[:, 0]
        else:
            up = self.upsample(y.transpose(1, 2).reshape(b, -1, s, s, s))
            trans = self.refine(torch.cat([up, feats], dim=1))[:, 0]

        m = lang_mask.unsqueeze(-1).to(lang.dtype)
        lang_pool = (lang * m).sum(1) / m.sum(1).clamp_min(1.0)
        pooled = torch.cat([y.amax(1), y.mean(1), lang_pool], dim=-1)
        h = self.head_mlp(pooled)
        r = cfg.rotation_bins
        rot = h[:, : 3 * r].reshape(b, 3, r)
        return trans, rot, h[:, 3 * r : 3 * r + 2], h[:, 3 * r + 2 :]
