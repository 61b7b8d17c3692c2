"""openpi_bridge.tokenizer with a SentencePiece model trained inside the test."""

from __future__ import annotations

import logging
import random

import numpy as np
import pytest
import sentencepiece

from openpi_bridge import tokenizer as tok

_WORDS = (
    "pick up the red green blue block place it in box open close drawer wipe board insert plug socket".split()
)


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    """A 400-piece BPE model over pi0.5-style prompts; PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3),
    no normalization and whitespace kept as Gemma's tokenizer does; byte fallback covers '\\n'."""
    rng = random.Random(0)
    sentences = [
        "Task: "
        + " ".join(rng.choice(_WORDS) for _ in range(rng.randint(3, 9)))
        + ", State: "
        + " ".join(str(rng.randint(-1, 255)) for _ in range(rng.randint(2, 8)))
        + "; Action: "
        for _ in range(400)
    ]
    prefix = tmp_path_factory.mktemp("spm") / "tiny"
    return tok.train_sentencepiece(sentences, prefix, 400)


@pytest.fixture(scope="module")
def sp(model_path):
    return sentencepiece.SentencePieceProcessor(model_file=str(model_path))


def test_discretize_state_bins_and_edges():
    step = 2.0 / 256
    state = np.array(
        [-1.0, 1.0, -1.5, 1.5, 0.0, -1 + step, np.nextafter(-1 + step, -2), 0.99, 1 - step, 1 - step / 2],
        dtype=np.float64,
    )
    # -1 is bin 0, 1 and anything above the last left edge (1 - 2/256) is 255, below -1 is -1 (np.digitize).
    assert tok.discretize_state(state).tolist() == [0, 255, -1, 255, 128, 1, 0, 254, 255, 255]
    assert tok.discretize_state(np.float32([0.3, -0.3])).tolist() == [166, 89]  # floor((x + 1) * 128)
    with pytest.raises(ValueError, match=r"state: non-finite value nan at channel 1"):
        tok.discretize_state(np.array([0.0, np.nan]))
    with pytest.raises(ValueError, match=r"state: expected shape \(s,\), got \(2, 3\)"):
        tok.discretize_state(np.zeros((2, 3)))


def test_format_prompt_exact_string():
    state = np.array([-1.0, 0.0, 1.0, -2.0])
    assert tok.format_prompt("  pick_up the\nred block \n", state) == (
        "Task: pick up the red block, State: 0 128 255 -1;\nAction: "
    )
    assert tok.format_prompt("  open_drawer\n", None) == "open drawer"


def test_pi05_tokens_equal_direct_sentencepiece_encode(model_path, sp):
    t = tok.PaligemmaTokenizer(model_path, max_len=48)
    assert t.vocab_size == 400
    tokens, mask = t.tokenize("Insert_the plug", np.array([0.5, -0.25, 1.0], np.float32))
    expected = [2] + sp.encode("Task: Insert the plug, State: 192 96 255;\nAction: ")
    n = len(expected)
    assert 10 < n < 48
    assert tokens.dtype == np.int32 and mask.dtype == np.bool_ and tokens.shape == mask.shape == (48,)
    assert tokens[:n].tolist() == expected
    assert tokens[n:].tolist() == [0] * (48 - n)
    assert mask.tolist() == [True] * n + [False] * (48 - n)
    assert t.decode(tokens[1:n]) == "Task: Insert the plug, State: 192 96 255;\nAction: "


def test_pi0_format_without_state(model_path, sp):
    t = tok.PaligemmaTokenizer(model_path, max_len=20)
    tokens, mask = t.tokenize(" wipe_board ")
    expected = [2] + sp.encode("wipe board") + sp.encode("\n")
    assert tokens[: len(expected)].tolist() == expected and int(mask.sum()) == len(expected)


def test_truncation_warns_and_exact_fit_does_not(model_path, sp, caplog):
    state = np.linspace(-1, 1, 32)
    full = [2] + sp.encode(tok.format_prompt("place the block in the box", state))
    assert len(full) > 30
    caplog.set_level(logging.WARNING, logger=tok.__name__)
    t = tok.PaligemmaTokenizer(model_path, max_len=30)
    tokens, mask = t.tokenize("place the block in the box", state)
    assert tokens.tolist() == full[:30] and mask.all()
    assert f"Token length ({len(full)}) exceeds max length (30), truncating" in caplog.text
    caplog.clear()
    exact = tok.PaligemmaTokenizer(model_path, max_len=len(full))
    tokens, mask = exact.tokenize("place the block in the box", state)
    assert tokens.tolist() == full and mask.all() and caplog.text == ""


def test_tokenize_batch_stacks_rows(model_path):
    t = tok.PaligemmaTokenizer(model_path, max_len=40)
    states = np.array([[0.0, 0.5], [1.0, -1.0]])
    tokens, mask = t.tokenize_batch(["open the box", "close it"], states)
    assert tokens.shape == mask.shape == (2, 40)
    for i, (p, s) in enumerate([("open the box", states[0]), ("close it", states[1])]):
        row_t, row_m = t.tokenize(p, s)
        np.testing.assert_array_equal(tokens[i], row_t)
        np.testing.assert_array_equal(mask[i], row_m)
    with pytest.raises(ValueError, match=r"states: expected shape \(2, s\), got \(3, 2\)"):
        t.tokenize_batch(["a", "b"], np.zeros((3, 2)))


def test_bad_model_files(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"SentencePiece model file not found: .*missing.model"):
        tok.PaligemmaTokenizer(tmp_path / "missing.model")
    junk = tmp_path / "junk.model"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"junk.model is not a SentencePiece model"):
        tok.PaligemmaTokenizer(junk)
