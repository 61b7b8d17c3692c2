"""psr_jax.moe against plain references written here (numpy loops, hand-computed losses)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psr_jax.moe import MoEFeedForward, expert_capacity, expert_ffn, moe_stats, route

E, K, D, F = 4, 2, 8, 16


def _gelu(x):
    # tanh approximation (flax.linen.gelu's default)
    return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))


def _expert(p, e, x):
    return (_gelu(x @ p["gate"][e]) * (x @ p["up"][e])) @ p["down"][e]


def _softmax(z):
    z = z - z.max(-1, keepdims=True)
    return np.exp(z) / np.exp(z).sum(-1, keepdims=True)


def _reference_moe(p, x, mask, capacity):
    """Per-token loop: top-2 experts, renormalised gates, GShard priority (all 1st choices, then 2nd)."""
    g, s, _ = x.shape
    y = np.zeros_like(x)
    kept = np.zeros((g, s, K), bool)
    for gi in range(g):
        probs = _softmax(x[gi] @ p["router"])
        choices = np.argsort(-probs, axis=-1, kind="stable")[:, :K]
        fill = [0] * E
        for k in range(K):
            for si in range(s):
                if not mask[gi, si]:
                    continue
                e = choices[si, k]
                if fill[e] < capacity:
                    kept[gi, si, k] = True
                fill[e] += 1
        for si in range(s):
            gates = probs[si, choices[si]] / probs[si, choices[si]].sum()
            for k in range(K):
                if kept[gi, si, k]:
                    y[gi, si] += gates[k] * _expert(p, choices[si, k], x[gi, si])
    return y, kept


@pytest.fixture(scope="module")
def layer_fns():
    """Two jitted layers (ample capacity / capacity factor 1.0) sharing one parameter set."""
    ample = MoEFeedForward(num_experts=E, top_k=K, hidden=F, capacity_factor=100.0)
    tight = MoEFeedForward(num_experts=E, top_k=K, hidden=F, capacity_factor=1.0)
    x = jax.random.normal(jax.random.key(0), (3, 12, D))
    params = ample.init(jax.random.key(1), x, jnp.ones(x.shape[:2], bool))
    return jax.jit(ample.apply), jax.jit(tight.apply), params


def _np_params(params):
    return {k: np.asarray(v, np.float64) for k, v in params["params"].items()}


def test_expert_capacity():
    assert expert_capacity(12, 4, 2, 1.0) == 6
    assert expert_capacity(12, 4, 2, 1.25) == 8  # ceil(7.5)
    assert expert_capacity(12, 4, 2, 100.0) == 12  # never above s
    assert expert_capacity(1, 4, 2, 0.01) == 1


def test_ample_capacity_equals_gate_weighted_sum_of_two_experts(layer_fns):
    ample, _, params = layer_fns
    x = np.asarray(jax.random.normal(jax.random.key(2), (3, 12, D)), np.float32)
    mask = np.ones((3, 12), bool)
    mask[1, 7:] = False  # masked tokens get exactly zero
    y, stats = ample(params, x, mask)
    y_ref, kept_ref = _reference_moe(_np_params(params), x.astype(np.float64), mask, capacity=12)
    assert kept_ref[mask].all()
    np.testing.assert_allclose(np.asarray(y), y_ref, atol=2e-5, rtol=1e-5)
    assert np.all(np.asarray(y)[1, 7:] == 0.0)
    assert float(stats.dropped_fraction) == 0.0
    np.testing.assert_allclose(float(jnp.sum(stats.expert_load)), 1.0, rtol=1e-6)


def test_capacity_one_drops_exactly_the_gshard_overflow(layer_fns):
    _, tight, params = layer_fns
    # Skew the router: a large bias direction towards expert 0, second preference mostly expert 1.
    p = jax.tree_util.tree_map(lambda a: a, params)
    router = np.asarray(p["params"]["router"]).copy()
    router[0] = [6.0, 3.0, 0.0, -1.0]
    p["params"]["router"] = jnp.asarray(router)
    x = np.array(jax.random.normal(jax.random.key(3), (3, 12, D)), np.float32)
    x[..., 0] = np.abs(x[..., 0]) + 1.0
    mask = np.ones((3, 12), bool)
    mask[2, ::3] = False  # masked tokens take no capacity
    capacity = expert_capacity(12, E, K, 1.0)  # 6
    y, stats = tight(p, x, mask)
    y_ref, kept_ref = _reference_moe(_np_params(p), x.astype(np.float64), mask, capacity)

    logits = jnp.einsum("gsd,de->gse", jnp.asarray(x), p["params"]["router"])
    routing = route(logits, jnp.asarray(mask), K, capacity)
    np.testing.assert_array_equal(np.asarray(routing.kept), kept_ref)
    n_dropped = int((~kept_ref[mask]).sum())
    assert n_dropped >= 10  # the skew really overflows expert 0
    np.testing.assert_allclose(float(stats.dropped_fraction), n_dropped / (mask.sum() * K), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(y), y_ref, atol=2e-5, rtol=1e-5)
    fully_dropped = mask & ~kept_ref.any(-1)
    assert fully_dropped.any()
    assert np.all(np.asarray(y)[fully_dropped] == 0.0)  # overflow passes through the residual only


def test_aux_losses_equal_hand_computed_values():
    # token 0: probs (0.1, 0.2, 0.3, 0.4); token 1: probs (0.1, 0.1, 0.1, 0.7); both logsumexp = log 10.
    # token 2 is masked and must not count.
    logits = jnp.log(jnp.array([[[1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 7.0], [50.0, 1.0, 1.0, 1.0]]]))
    mask = jnp.array([[True, True, False]])
    routing = route(logits, mask, 2, capacity=3)
    stats = moe_stats(logits, routing, mask)
    # f = (0, 0, 0, 1) (both tokens' 1st choice is e3); P = mean probs = (0.1, 0.15, 0.2, 0.55)
    np.testing.assert_allclose(float(stats.load_balance_loss), 4 * 0.55, rtol=1e-6)
    np.testing.assert_allclose(float(stats.router_z_loss), math.log(10.0) ** 2, rtol=1e-6)
    np.testing.assert_allclose(float(stats.route_loss), 2.2 + math.log(10.0) ** 2, rtol=1e-6)
    ent0 = -sum(q * math.log(q) for q in (0.1, 0.2, 0.3, 0.4))
    ent1 = -sum(q * math.log(q) for q in (0.1, 0.1, 0.1, 0.7))
    np.testing.assert_allclose(float(stats.router_entropy), (ent0 + ent1) / 2, rtol=1e-6)
    # gates renormalised over the two chosen experts: token 0 -> e3 0.4/0.7, e2 0.3/0.7
    np.testing.assert_allclose(np.asarray(routing.gate[0, 0]), [0.4 / 0.7, 0.3 / 0.7], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(routing.expert_index[0, :2]), [[3, 2], [3, 0]])
    # kept assignments: e3 twice, e2 once, e0 once -> load (0.25, 0, 0.25, 0.5)
    np.testing.assert_allclose(np.asarray(stats.expert_load), [0.25, 0.0, 0.25, 0.5], rtol=1e-6)
    assert float(stats.dropped_fraction) == 0.0


def test_gradients_reach_router_and_every_expert(layer_fns):
    ample, _, params = layer_fns
    x = jax.random.normal(jax.random.key(4), (3, 12, D))
    mask = jnp.ones((3, 12), bool)

    def loss(p):
        y, stats = ample(p, x, mask)
        return jnp.mean(jnp.square(y)) + stats.route_loss

    grads = jax.grad(loss)(params)["params"]
    assert float(jnp.abs(grads["router"]).sum()) > 0.0
    for name in ("gate", "up", "down"):
        per_expert = jnp.abs(grads[name]).sum(axis=(1, 2))
        assert np.all(np.asarray(per_expert) > 0.0), name


def test_bad_mask_shape_names_expected_and_actual():
    layer = MoEFeedForward(num_experts=E, top_k=K, hidden=F, capacity_factor=1.0)
    with pytest.raises(ValueError, match=r"token_mask bool\[g, s\].*token_mask bool\[2, 5\]"):
        layer.init(jax.random.key(0), jnp.zeros((2, 4, D)), jnp.ones((2, 5), bool))


def test_compiled_flops_of_top2_are_at_most_0_6_of_all_four_experts():
    # XLA's cost analysis of the forward pass at capacity factor 1.0, dispatch and combine included,
    # against every expert evaluated on every token (bench/moe.py measures the same at width >= 512).
    d, f, g, s = 128, 512, 2, 64
    layer = MoEFeedForward(num_experts=E, top_k=K, hidden=f, capacity_factor=1.0)
    x = jax.random.normal(jax.random.key(5), (g, s, d))
    mask = jnp.ones((g, s), bool)
    params = jax.jit(layer.init)(jax.random.key(6), x, mask)

    def all_experts(p, x):
        p = p["params"]
        probs = jax.nn.softmax(jnp.einsum("gsd,de->gse", x, p["router"]), axis=-1)
        y = expert_ffn(jnp.broadcast_to(x[:, None], (g, E, s, d)), p["gate"], p["up"], p["down"])
        return jnp.einsum("gesd,gse->gsd", y, probs)

    def flops(fn, *args):
        cost = jax.jit(fn).lower(*args).compile().cost_analysis()
        return float((cost[0] if isinstance(cost, list | tuple) else cost)["flops"])

    ratio = flops(lambda p, x, m: layer.apply(p, x, m)[0], params, x, mask) / flops(all_experts, params, x)
    assert ratio <= 0.6, ratio
    assert ratio >= 0.45, ratio  # the two chosen experts' work is really done
