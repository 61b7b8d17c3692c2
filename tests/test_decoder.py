"""Prediction decoder on the tiny preset: shapes, every level is read, level identity, masks, errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psr_jax.config import get_config
from psr_jax.decoder import PredictionDecoder

B = 2


@pytest.fixture(scope="module")
def decoder():
    cfg = get_config("tiny")
    dec = PredictionDecoder(cfg)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(cfg.num_layers, B, cfg.num_tokens, cfg.width)).astype(np.float32)
    z_mask = np.ones((B, cfg.num_tokens), bool)
    z_mask[1, cfg.num_visual_slots : cfg.num_visual_slots + 2] = False  # two masked F/T frames
    params = jax.jit(dec.init)(jax.random.key(0), z, z_mask)
    apply = jax.jit(lambda p, z, m: dec.apply(p, z, m))
    return cfg, apply, params, z, z_mask


def _flat(pred):
    return np.concatenate([np.asarray(x).reshape(B, -1) for x in (pred.future_ft, pred.future_effort, pred.displacement)], 1)


def test_output_shapes_and_dtypes(decoder):
    cfg, apply, params, z, z_mask = decoder
    pred = apply(params, z, z_mask)
    assert pred.future_ft.shape == (B, cfg.horizon, cfg.ft_channels)
    assert pred.future_effort.shape == (B, cfg.horizon, cfg.effort_channels)
    assert pred.displacement.shape == (B, cfg.action_dim)
    assert {x.dtype for x in (pred.future_ft, pred.future_effort, pred.displacement)} == {jnp.dtype(jnp.float32)}
    # target-specific queries: p + p + A learned queries of the decoder width
    p = params["params"]
    assert p["ft_queries"].shape == (cfg.horizon, cfg.decoder.width)
    assert p["effort_queries"].shape == (cfg.horizon, cfg.decoder.width)
    assert p["displacement_queries"].shape == (cfg.action_dim, cfg.decoder.width)
    assert p["level_embedding"].shape == (cfg.num_layers, cfg.decoder.width)


def test_every_level_of_z_reaches_every_head(decoder):
    _, apply, params, z, z_mask = decoder
    base = _flat(apply(params, z, z_mask))
    for level in range(z.shape[0]):
        z2 = z.copy()
        z2[level, 0, 0] += 1.0
        out = _flat(apply(params, z2, z_mask))
        assert np.all(out[0] != base[0]), level  # every output of example 0 moves
        np.testing.assert_array_equal(out[1], base[1])  # example 1 untouched


def test_level_embeddings_distinguish_levels(decoder):
    _, apply, params, z, z_mask = decoder
    swapped = z[[1, 0, 2, 3, 4, 5]]
    assert not np.allclose(_flat(apply(params, swapped, z_mask)), _flat(apply(params, z, z_mask)))
    # with equal level embeddings, the decoder cannot tell levels apart: swapping is invisible
    same = jax.tree_util.tree_map(lambda a: a, params)
    same["params"]["level_embedding"] = jnp.zeros_like(params["params"]["level_embedding"])
    np.testing.assert_allclose(_flat(apply(same, swapped, z_mask)), _flat(apply(same, z, z_mask)), rtol=1e-5, atol=1e-6)


def test_masked_z_tokens_change_nothing(decoder):
    cfg, apply, params, z, z_mask = decoder
    base = _flat(apply(params, z, z_mask))
    z2 = z.copy()
    z2[:, 1, cfg.num_visual_slots : cfg.num_visual_slots + 2] = np.nan  # masked keys, at every level
    np.testing.assert_array_equal(_flat(apply(params, z2, z_mask)), base)


def test_wrong_z_shape_names_key():
    cfg = get_config("tiny")
    z = jnp.zeros((5, B, cfg.num_tokens, cfg.width))
    with pytest.raises(ValueError, match=r"z: expected float\[L=6, B=2, N=16, D=32\], got float32\[5, 2, 16, 32\]"):
        PredictionDecoder(cfg).init(jax.random.key(0), z, jnp.ones((B, cfg.num_tokens), bool))


def test_residual_heads_start_at_persistence():
    """DecoderConfig.residual: F/T and effort heads emit changes from the last observed frame and start at
    zero, so a fresh decoder plus `add_last_observed` is exactly the persistence baseline; the
    displacement head is unchanged."""
    from psr_jax import losses

    base = get_config("tiny")
    cfg = base.replace(decoder=base.decoder.__class__(**{**base.decoder.__dict__, "residual": True}))
    dec = PredictionDecoder(cfg)
    rng = np.random.default_rng(1)
    z = rng.normal(size=(cfg.num_layers, B, cfg.num_tokens, cfg.width)).astype(np.float32)
    z_mask = np.ones((B, cfg.num_tokens), bool)
    params = dec.init(jax.random.key(0), z, z_mask)
    pred = dec.apply(params, z, z_mask)
    np.testing.assert_array_equal(np.asarray(pred.future_ft), 0.0)
    np.testing.assert_array_equal(np.asarray(pred.future_effort), 0.0)
    assert np.abs(np.asarray(pred.displacement)).max() > 0
    ft_h = rng.normal(size=(B, cfg.history, cfg.ft_channels)).astype(np.float32)
    eff_h = rng.normal(size=(B, cfg.history, cfg.effort_channels)).astype(np.float32)
    mask = np.ones((B, cfg.history), bool)
    mask[1, -2:] = False  # example 1's last observed frame is h-3
    full = losses.add_last_observed(pred, ft_h, eff_h, mask)
    base_pred = losses.persistence_baseline(ft_h, eff_h, mask, cfg.horizon, np.zeros((B, cfg.action_dim), np.float32))
    np.testing.assert_array_equal(np.asarray(full.future_ft), np.asarray(base_pred.future_ft))
    np.testing.assert_array_equal(np.asarray(full.future_effort), np.asarray(base_pred.future_effort))
    np.testing.assert_array_equal(np.asarray(full.displacement), np.asarray(pred.displacement))
    plain = PredictionDecoder(base).init(jax.random.key(0), z, z_mask)
    assert np.abs(np.asarray(plain["params"]["ft_head"]["kernel"])).max() > 0  # default: unchanged


def test_history_filter_starts_at_persistence_and_filters_the_history():
    """DecoderConfig.history_filter: zero weights at init (exactly persistence with `add_last_observed`);
    weights w[p, j] add sum_j w[p, j] (x_j - x_last) over the valid history frames, here the mean of the
    last two frames at one future step; masked frames add nothing; without the history it says so."""
    import dataclasses

    from psr_jax import losses

    base = get_config("tiny")
    cfg = base.replace(decoder=dataclasses.replace(base.decoder, residual=True, history_filter=True))
    dec = PredictionDecoder(cfg)
    rng = np.random.default_rng(2)
    z = rng.normal(size=(cfg.num_layers, B, cfg.num_tokens, cfg.width)).astype(np.float32)
    z_mask = np.ones((B, cfg.num_tokens), bool)
    ft_h = rng.normal(size=(B, cfg.history, cfg.ft_channels)).astype(np.float32)
    eff_h = rng.normal(size=(B, cfg.history, cfg.effort_channels)).astype(np.float32)
    mask = np.ones((B, cfg.history), bool)
    mask[1, -1] = False  # example 1's last observed frame is h-2, and its frame h-3 is its previous one
    history = (ft_h, eff_h, mask)
    params = dec.init(jax.random.key(0), z, z_mask, history=history)["params"]
    assert params["ft_history_filter"].shape == (cfg.horizon, cfg.history)
    assert params["effort_history_filter"].shape == (cfg.horizon, cfg.history)
    full = losses.add_last_observed(dec.apply({"params": params}, z, z_mask, history=history), *history)
    persist = losses.persistence_baseline(ft_h, eff_h, mask, cfg.horizon, np.zeros((B, cfg.action_dim), np.float32))
    np.testing.assert_array_equal(np.asarray(full.future_ft), np.asarray(persist.future_ft))
    np.testing.assert_array_equal(np.asarray(full.future_effort), np.asarray(persist.future_effort))

    w = np.zeros((cfg.horizon, cfg.history), np.float32)
    w[3, -2] = 0.5 / cfg.decoder.history_filter_scale  # step 3: + 0.5 (frame h-2 - last)
    params = {**params, "ft_history_filter": jnp.asarray(w)}
    full = losses.add_last_observed(dec.apply({"params": params}, z, z_mask, history=history), *history)
    ft = np.asarray(full.future_ft)
    np.testing.assert_allclose(ft[0, 3], 0.5 * (ft_h[0, -1] + ft_h[0, -2]), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ft[1, 3], ft_h[1, -2], rtol=1e-6, atol=1e-6)  # frame h-2 is example 1's last
    np.testing.assert_array_equal(np.delete(ft, 3, axis=1), np.delete(np.asarray(persist.future_ft), 3, axis=1))
    with pytest.raises(ValueError, match="history_filter"):
        dec.apply({"params": params}, z, z_mask)
