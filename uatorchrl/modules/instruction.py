"""Offline, pluggable language-instruction encoders for the voxel actor.

PerAct embeds the instruction with a frozen CLIP RN50 text tower (77 tokens x 512). That needs a
hub download at run time, which this library avoids by default: :class:`WordEmbeddingEncoder`
is a small learned word-embedding encoder over a fixed vocabulary built from every instruction
in :data:`uatorchrl.envs.tasks.TASKS` (plus any extra words you give it). It is trained end to
end with the actor and needs no network access.

Plugging another encoder: :class:`~uatorchrl.modules.actor.VoxelActor` accepts any
``nn.Module`` that has an integer ``dim`` attribute and whose ``forward(list[str])`` returns
``(tokens [B, L, dim] float, mask [B, L] bool)`` with ``mask`` True at real (non-padding)
tokens, e.g. a wrapper around a frozen CLIP / T5 text model whose weights you load yourself::

    class ClipEncoder(nn.Module):
        dim = 512
        def forward(self, texts):
            ...  # tokenise, run the frozen text model
            return tokens, mask

    actor = VoxelActor.from_config(cfg, encoder=ClipEncoder())

Examples:
    >>> from uatorchrl.modules.instruction import WordEmbeddingEncoder
    >>> enc = WordEmbeddingEncoder(dim=8, max_tokens=6)
    >>> tokens, mask = enc(["pick up the red cube", "push the zorblax"])
    >>> tokens.shape, mask.tolist()
    (torch.Size([2, 6, 8]), [[True, True, True, True, True, False], [True, True, True, False, False, False]])
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Iterable, Sequence

import torch
from torch import nn

__all__ = ["WordEmbeddingEncoder", "default_vocabulary", "split_words"]

_NON_LETTERS = re.compile(r"[^a-z]+")


def split_words(text: str) -> list[str]:
    """Lowercase ``text`` and split it on runs of non-letters (digits, spaces, punctuation)."""
    return [w for w in _NON_LETTERS.split(text.lower()) if w]


def default_vocabulary(extra: Iterable[str] = ()) -> tuple[str, ...]:
    """The sorted, de-duplicated words of every task instruction in ``TASKS`` plus ``extra``.

    ``extra`` items are instructions or words; they are split like instructions.
    """
    from uatorchrl.envs.tasks import TASKS  # lazy: keeps this module import-light

    words: set[str] = set()
    for spec in TASKS.values():
        for text in spec.instructions:
            words.update(split_words(text))
    for text in extra:
        words.update(split_words(text))
    return tuple(sorted(words))


class WordEmbeddingEncoder(nn.Module):
    """Learned word + position embeddings over a fixed vocabulary: the offline default encoder.

    Token ids: ``0`` is padding, ``1..len(vocab)`` the vocabulary words (sorted, so ids are the
    same in every process and instance), and the ``n_hash`` ids after those are buckets for
    out-of-vocabulary words, chosen with ``zlib.crc32`` (stable across runs, unlike Python's
    salted ``hash``). Instructions are padded / truncated to ``max_tokens``. The padded id rows
    of each distinct string are cached, so repeated instructions are not re-tokenised.

    Args:
        dim: embedding width (the ``dim`` attribute the actor reads).
        max_tokens: the fixed token length ``L`` (default 16).
        n_hash: number of hash buckets for out-of-vocabulary words.
        extra_vocabulary: instructions or words added to the vocabulary built from ``TASKS``.
        vocabulary: use exactly these words (sorted, de-duplicated) instead of building one.

    Examples:
        >>> enc = WordEmbeddingEncoder(dim=4, max_tokens=4, n_hash=8)
        >>> ids = enc.token_ids(["Pick up the red cube!"])
        >>> ids.shape, bool((ids[0] > 0).all())
        (torch.Size([1, 4]), True)
        >>> enc.is_hashed(enc.token_ids(["qwzx"])[0, 0].item())
        True
    """

    def __init__(
        self,
        dim: int = 128,
        max_tokens: int = 16,
        n_hash: int = 64,
        extra_vocabulary: Iterable[str] = (),
        vocabulary: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        if max_tokens < 1 or n_hash < 1 or dim < 1:
            raise ValueError(
                f"dim, max_tokens and n_hash must be >= 1, got {dim}, {max_tokens}, {n_hash}"
            )
        if vocabulary is None:
            vocab = default_vocabulary(extra_vocabulary)
        else:
            vocab = tuple(sorted({w for v in vocabulary for w in split_words(v)}))
        self.dim = int(dim)
        self.max_tokens = int(max_tokens)
        self.n_hash = int(n_hash)
        self.vocabulary: tuple[str, ...] = vocab
        self._word_id = {w: i + 1 for i, w in enumerate(vocab)}
        self.num_ids = 1 + len(vocab) + self.n_hash
        self.embedding = nn.Embedding(self.num_ids, self.dim, padding_idx=0)
        self.position = nn.Parameter(torch.randn(self.max_tokens, self.dim) * 0.02)
        self.norm = nn.LayerNorm(self.dim)
        self._cache: dict[str, tuple[int, ...]] = {}

    def word_id(self, word: str) -> int:
        """Id of one (already lowercased) word: its vocabulary id, or its hash bucket."""
        idx = self._word_id.get(word)
        if idx is not None:
            return idx
        return 1 + len(self.vocabulary) + zlib.crc32(word.encode("utf-8")) % self.n_hash

    def is_hashed(self, token_id: int) -> bool:
        """Whether ``token_id`` is an out-of-vocabulary hash bucket."""
        return token_id > len(self.vocabulary)

    def _ids(self, text: str) -> tuple[int, ...]:
        ids = self._cache.get(text)
        if ids is None:
            if not isinstance(text, str):
                raise TypeError(f"instructions must be strings, got {type(text).__name__}")
            row = [self.word_id(w) for w in split_words(text)][: self.max_tokens]
            ids = tuple(row + [0] * (self.max_tokens - len(row)))
            self._cache[text] = ids
        return ids

    def token_ids(self, texts: Sequence[str]) -> torch.Tensor:
        """Padded token ids ``[B, max_tokens]`` (long, on the embedding's device)."""
        rows = [self._ids(t) for t in texts]
        device = self.embedding.weight.device
        if device.type == "meta":
            return torch.zeros(len(rows), self.max_tokens, dtype=torch.long, device=device)
        return torch.tensor(rows, dtype=torch.long, device=device).reshape(-1, self.max_tokens)

    def forward(self, texts: Sequence[str] | str) -> tuple[torch.Tensor, torch.Tensor]:
        """Embed a list of instructions.

        Args:
            texts: ``B`` instruction strings (a single string counts as ``B = 1``).

        Returns:
            ``(tokens [B, max_tokens, dim], mask [B, max_tokens] bool)``, mask True at words.
        """
        if isinstance(texts, str):
            texts = [texts]
        ids = self.token_ids(list(texts))
        mask = ids != 0
        tokens = self.norm(self.embedding(ids) + self.position)
        return tokens * mask.unsqueeze(-1).to(tokens.dtype), mask

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, max_tokens={self.max_tokens}, vocabulary={len(self.vocabulary)}, "
            f"n_hash={self.n_hash}"
        )
