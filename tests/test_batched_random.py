"""`openpi_bridge.batched_random`: the gathered random draws give the unbatched program's values (bits
exactly; a float transform within one ulp where XLA folds constants differently), and compile fewer kernels."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpi_bridge import batched_random as batched_random_lib
from openpi_bridge.batched_random import SMALL_DRAW, batched_init, batched_random
from psr_jax.config import get_config
from psr_jax.decoder import PredictionDecoder
from psr_jax.params import decoder_input_specs, init_decoder_params

# Small, odd, 3-D, a scalar, an empty one and one above SMALL_DRAW (drawn in its own shape).
SHAPES = [(3, 4), (10, 32), (7,), (2, 3, 5), (), (0, 4), (SMALL_DRAW + 3,), (32, 32), (3, 4)]


DRAWS = {
    "bits": lambda k, s: jax.random.bits(k, s),
    "uniform": lambda k, s: jax.random.uniform(k, s, minval=-0.5, maxval=2.0),
    "normal": lambda k, s: jax.random.normal(k, s) * 0.02,
    "truncated_normal": lambda k, s: jax.random.truncated_normal(k, -2.0, 2.0, s) * 0.3,
    "fold_in": lambda k, s: jax.random.normal(jax.random.fold_in(k, 7), s),
}


def _every_draw(key):
    keys = jax.random.split(key, len(DRAWS) * len(SHAPES)).reshape(len(DRAWS), len(SHAPES))
    return {name: [draw(k, s) for k, s in zip(keys[i], SHAPES, strict=True)] for i, (name, draw) in enumerate(DRAWS.items())}


def test_gathered_draws_are_the_unbatched_draws():
    """The bits exactly; the floats made from them within one ulp (XLA folds `sqrt(2) * 0.02` for a leaf
    alone but not for the rows of a stack that other leaves share), and most of them exactly."""
    ref = jax.jit(_every_draw)(jax.random.key(5))
    got = jax.jit(batched_random(_every_draw))(jax.random.key(5))
    exact = 0
    for name in DRAWS:
        for r, g, shape in zip(ref[name], got[name], SHAPES, strict=True):
            r, g = np.asarray(r), np.asarray(g)
            assert g.shape == shape and g.dtype == r.dtype
            if name == "bits":
                np.testing.assert_array_equal(g, r, err_msg=f"{name} {shape}")
            else:
                np.testing.assert_array_max_ulp(g, r, maxulp=1)
            exact += bool(np.array_equal(g, r))
    assert exact >= 0.75 * len(DRAWS) * len(SHAPES), exact


def test_a_scale_per_leaf_is_within_one_ulp():
    """Per-leaf constant scales are stacked, so XLA cannot fold sqrt(2) * scale into one constant as it
    does per leaf: equal within one ulp (most elements exactly)."""
    def f(key):
        keys = jax.random.split(key, 4)
        return [jax.random.normal(k, (8, 16)) * (0.01 * (i + 1)) for i, k in enumerate(keys)]

    ref, got = jax.jit(f)(jax.random.key(0)), jax.jit(batched_random(f))(jax.random.key(0))
    for r, g in zip(ref, got, strict=True):
        np.testing.assert_array_max_ulp(np.asarray(g), np.asarray(r), maxulp=1)


def test_draws_inside_a_scan_and_eager_calls_are_unchanged():
    def f(key, x):
        def body(c, k):
            return c + jax.random.normal(k, (3,)), jax.random.uniform(k, (2, 2))
        c, ys = jax.lax.scan(body, x, jax.random.split(key, 4))
        return {"c": c, "ys": ys, "extra": jax.random.normal(key, (5, 5))}

    x = jnp.arange(3.0)
    ref = jax.jit(f)(jax.random.key(1), x)
    got = batched_random(f)(jax.random.key(1), x)  # eagerly: equation by equation
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), ref, got)


def test_psr_decoder_init_equals_flax_init_and_compiles_fewer_kernels():
    """The decoder has every initializer the encoder uses (truncated normal, normal queries, zeros, ones);
    its plain flax init is the reference (the encoder's would only cost more compile)."""
    cfg = get_config("tiny")
    key = jax.random.key(3)
    model = PredictionDecoder(cfg)

    def flax_init(k):
        return model.init(k, *[jnp.zeros(s.shape, s.dtype) for s in decoder_input_specs(cfg)])

    plain = jax.jit(flax_init).lower(key).compile()
    gathered = jax.jit(batched_random(flax_init)).lower(key).compile()
    ref, got = plain(key), init_decoder_params(cfg, key)
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a), np.asarray(b)), gathered(key), got)
    assert jax.tree.structure(ref) == jax.tree.structure(got)
    exact = 0
    for r, g in zip(jax.tree.leaves(ref), jax.tree.leaves(got), strict=True):
        np.testing.assert_array_max_ulp(np.asarray(g), np.asarray(r), maxulp=1)
        exact += bool(np.array_equal(np.asarray(g), np.asarray(r)))
    assert exact >= len(jax.tree.leaves(ref)) // 2  # the guarantee is one ulp; most leaves are exact

    def fusions(compiled):
        return len(re.findall(r"= \S+ fusion\(", compiled.as_text()))

    assert fusions(gathered) < 0.5 * fusions(plain), (fusions(gathered), fusions(plain))


def test_batched_init_decorates_a_method_and_keeps_the_outer_shardings():
    class Model:
        @batched_init
        def init(self, rng):
            k1, k2 = jax.random.split(rng)
            return {"w": jax.random.normal(k1, (4, 6)), "b": jax.random.uniform(k2, (6,))}

    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    out = jax.jit(Model().init, out_shardings=sharding)(jax.random.key(0))
    k1, k2 = jax.random.split(jax.random.key(0))
    np.testing.assert_array_equal(np.asarray(out["w"]), np.asarray(jax.jit(lambda k: jax.random.normal(k, (4, 6)))(k1)))
    assert out["b"].sharding == sharding and Model().init(jax.random.key(0))["b"].shape == (6,)


def test_eval_shape_runs_the_plain_function_and_changes_no_later_init(monkeypatch):
    """`batched_random.eval_shape` gives `jax.eval_shape`'s shapes without the gathered re-evaluation (which
    is made to fail here), resets itself after an error, and leaves the next real init gathered."""
    class Model:
        @batched_init
        def init(self, rng):
            k1, k2 = jax.random.split(rng)
            return {"w": jax.random.normal(k1, (4, 6)), "b": jax.random.uniform(k2, (6,), jnp.bfloat16)}

    model, key = Model(), jax.random.key(0)
    gathered = jax.eval_shape(model.init, key)
    real = batched_random_lib._Evaluator

    def refuse(*args, **kwargs):
        raise AssertionError("gathered inside eval_shape")

    monkeypatch.setattr(batched_random_lib, "_Evaluator", refuse)
    shapes = batched_random_lib.eval_shape(model.init, key)
    assert jax.tree.map(lambda x: (x.shape, x.dtype), shapes) == jax.tree.map(lambda x: (x.shape, x.dtype), gathered)

    def broken(rng):
        model.init(rng)
        raise ValueError("inside")

    with pytest.raises(ValueError, match="inside"):
        batched_random_lib.eval_shape(broken, key)
    with pytest.raises(AssertionError, match="gathered inside eval_shape"):  # outside: gathered again
        model.init(key)
    monkeypatch.setattr(batched_random_lib, "_Evaluator", real)
    k1, _ = jax.random.split(key)
    np.testing.assert_array_equal(np.asarray(model.init(key)["w"]),
                                  np.asarray(jax.jit(lambda k: jax.random.normal(k, (4, 6)))(k1)))
