"""pi0.5's prompt tokenizer: the task text plus the discretized state, as openpi's ``PaligemmaTokenizer``.

openpi (``src/openpi/models/tokenizer.py``) builds the pi0.5 prompt as::

    "Task: {cleaned}, State: {s_0 s_1 ... s_{n-1}};\\nAction: "

where ``cleaned`` is the prompt stripped, with ``_`` and newlines turned into spaces, and ``s_i`` is the
normalized state channel ``i`` discretized into 256 bins over [-1, 1] (``np.digitize`` against the 256 left
bin edges, minus one). The string is SentencePiece-encoded with BOS, then right-padded with id 0 and a
``False`` mask up to ``max_len``, or cut to ``max_len`` with a logged warning. Without a state, pi0's format
is used: ``encode(cleaned, bos) + encode("\\n")``.

Bins, as openpi computes them (a consequence of ``np.digitize``, kept for parity): ``-1 -> 0``,
``1 -> 255``, anything above ``1 - 2/256`` -> 255, and values *below* -1 -> ``-1`` (printed as ``"-1"``).
States are quantile-normalized (``norm_stats.quantile_normalize``) before this, so |s| > 1 means the robot
is beyond its 1st/99th percentile.

Shape letters: ``s`` state channels, ``l`` tokens (``max_len``), ``b`` batch.
"""

from __future__ import annotations

import logging
import os
import pathlib
from collections.abc import Sequence

import numpy as np
import sentencepiece

logger = logging.getLogger(__name__)

STATE_BINS = 256  # openpi: "256 discrete bins (assumed range after normalization: [-1, 1])"
PAD_ID = 0  # openpi pads the token list with False, i.e. id 0


def clean_text(prompt: str) -> str:
    """openpi's cleaning: strip, then ``_`` and newlines become spaces (no lowercasing for pi0/pi0.5)."""
    return prompt.strip().replace("_", " ").replace("\n", " ")


def discretize_state(state: np.ndarray) -> np.ndarray:
    """Bin index of each channel of ``state`` (s,): ``digitize(state, linspace(-1, 1, 257)[:-1]) - 1``.

    Raises on a non-1-D or non-finite state (openpi would silently put NaN into bin 255).
    """
    arr = np.asarray(state)
    if arr.ndim != 1:
        raise ValueError(f"state: expected shape (s,), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise TypeError(f"state: expected numbers, got dtype {arr.dtype}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"state: non-finite value {arr[bad[0]]} at channel {bad[0]}")
    edges = np.linspace(-1, 1, STATE_BINS + 1)[:-1]
    return np.digitize(arr, bins=edges) - 1


def format_prompt(prompt: str, state: np.ndarray | None) -> str:
    """The exact string pi0.5 encodes (``state`` given), or pi0's cleaned text (``state`` None)."""
    cleaned = clean_text(prompt)
    if state is None:
        return cleaned
    state_str = " ".join(str(int(b)) for b in discretize_state(state))
    return f"Task: {cleaned}, State: {state_str};\nAction: "


class PaligemmaTokenizer:
    """openpi's ``PaligemmaTokenizer`` on a local SentencePiece model file.

    The real model is big_vision's ``paligemma_tokenizer.model`` (vocabulary 257,152); openpi downloads it
    from ``gs://big_vision/``, here the caller passes a local copy.
    """

    def __init__(self, model_path: str | os.PathLike, max_len: int = 48) -> None:
        path = pathlib.Path(model_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"SentencePiece model file not found: {path}")
        if max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        try:
            self._sp = sentencepiece.SentencePieceProcessor(model_proto=path.read_bytes())
        except RuntimeError as e:
            raise ValueError(f"{path} is not a SentencePiece model: {e}") from e
        self.model_path = path
        self.max_len = max_len

    @property
    def vocab_size(self) -> int:
        return int(self._sp.vocab_size())

    def encode(self, text: str, *, add_bos: bool = False) -> list[int]:
        """Plain SentencePiece encoding (no cleaning, padding or truncation)."""
        return list(self._sp.encode(text, add_bos=add_bos))

    def decode(self, tokens: Sequence[int]) -> str:
        return self._sp.decode([int(t) for t in tokens])

    def tokenize(self, prompt: str, state: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(tokens int32 (l,), mask bool (l,)) with ``l = max_len``, exactly as openpi's ``tokenize``.

        ``state`` (s,) selects pi0.5's format (state in the prompt); ``None`` selects pi0's.
        """
        if not isinstance(prompt, str):
            raise TypeError(f"prompt: expected str, got {type(prompt).__name__}")
        text = format_prompt(prompt, state)
        if state is None:
            # pi0: "\n" is encoded on its own as the start-of-answer token.
            tokens = self.encode(text, add_bos=True) + self.encode("\n")
        else:
            tokens = self.encode(text, add_bos=True)
        n = len(tokens)
        if n > self.max_len:
            logger.warning(
                "Token length (%d) exceeds max length (%d), truncating. Consider increasing the "
                "`max_token_len` in your model config if this happens frequently. Prompt: %r",
                n,
                self.max_len,
                text,
            )
            tokens = tokens[: self.max_len]
        valid = min(n, self.max_len)
        out = np.full((self.max_len,), PAD_ID, dtype=np.int32)
        out[:valid] = tokens
        mask = np.zeros((self.max_len,), dtype=bool)
        mask[:valid] = True
        return out, mask

    def tokenize_batch(
        self, prompts: Sequence[str], states: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(tokens int32 (b, l), mask bool (b, l)) for ``prompts`` (b,) and ``states`` (b, s) or None."""
        if states is not None:
            states = np.asarray(states)
            if states.ndim != 2 or states.shape[0] != len(prompts):
                raise ValueError(f"states: expected shape ({len(prompts)}, s), got {states.shape}")
        rows = [self.tokenize(p, None if states is None else states[i]) for i, p in enumerate(prompts)]
        if not rows:
            return np.zeros((0, self.max_len), np.int32), np.zeros((0, self.max_len), bool)
        tokens, masks = zip(*rows, strict=True)
        return np.stack(tokens), np.stack(masks)


def train_sentencepiece(
    sentences: Sequence[str], model_prefix: str | os.PathLike, vocab_size: int, *, hard_vocab_limit: bool = True
) -> pathlib.Path:
    """Train a small BPE SentencePiece model with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3),
    no text normalization, whitespace kept and byte fallback; returns the `.model` path.

    For tests and demos only: the real PaliGemma tokenizer cannot be downloaded here. With
    `hard_vocab_limit=False`, `vocab_size` is an upper bound (the trainer stops early on little text),
    so every id fits an embedding table of `vocab_size` rows.
    """
    prefix = pathlib.Path(model_prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(sentences),
        model_prefix=str(prefix),
        vocab_size=vocab_size,
        hard_vocab_limit=hard_vocab_limit,
        model_type="bpe",
        byte_fallback=True,
        character_coverage=1.0,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        minloglevel=2,
    )
    return prefix.with_suffix(".model")
