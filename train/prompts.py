"""pi0.5 prompts of a dataset and a SentencePiece tokenizer trained on them (for test checkpoints only).

The embedded openpi checkpoint is a tiny random model with a 1024-row embedding, not PaliGemma's 257k
vocabulary, and no PaliGemma tokenizer can be downloaded here: runs on it tokenize with a small
SentencePiece model trained on the training split's prompts ("Task: ..., State: ...;\\nAction: ").
A real openpi checkpoint takes PaliGemma's tokenizer (`--set data.tokenizer=PATH`).
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterable
from typing import Any


def prompt_sentences(episodes: Iterable[Any], normalizer: Any) -> list[str]:
    """The bare instructions and the pi0.5 prompt string of every step of `episodes`."""
    from openpi_bridge.tokenizer import format_prompt

    sentences, instructions = [], set()
    for ep in episodes:
        states = normalizer.normalize(ep.task, "joint_state", ep.joint_state)
        instructions.add(ep.language_instruction)
        sentences.extend(format_prompt(ep.language_instruction, s) for s in states)
    return sorted(instructions) + sentences


def train_tokenizer(sentences: list[str], out_prefix: pathlib.Path, vocab_size: int) -> pathlib.Path:
    """A SentencePiece model of at most `vocab_size` pieces trained on `sentences`; returns the .model path."""
    from openpi_bridge.tokenizer import train_sentencepiece

    return train_sentencepiece(sentences, pathlib.Path(out_prefix), vocab_size, hard_vocab_limit=False)
