"""PSR encoder (+ decoder and Eq. (1) loss) on the tiny preset: shapes/dtypes per stage, masks, errors.

One jitted forward per compute dtype (module-scoped) serves every test here; the mask tests call it on
perturbed inputs and compare bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psr_jax import losses
from psr_jax import params as params_lib
from psr_jax.config import get_config
from psr_jax.decoder import PredictionDecoder
from psr_jax.encoder import STREAMS, PSREncoder

B = 3
INPUT_KEYS = (
    "image_tokens", "image_masks", "ft_history", "joint_state_history", "joint_effort_history",
    "history_mask", "joint_mask",
)  # fmt: skip
_CAPTURED = ("visual_slots", "ft_tokens", "proprio_tokens", "embeddings", "exchange", *STREAMS)


def make_batch(cfg, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)  # noqa: E731
    h, p, a = cfg.history, cfg.horizon, cfg.action_dim
    history_mask = np.ones((B, h), bool)
    history_mask[1, :2] = False  # example 1 starts 2 frames into its window
    joint_mask = np.zeros((B, a), bool)
    joint_mask[:, :7] = True
    image_masks = np.ones((B, cfg.num_cameras), bool)
    image_masks[2, 1] = False  # example 2 lacks its left wrist camera
    future_mask = np.ones((B, p), bool)
    future_mask[0, 6:] = False  # example 0's episode ends 6 steps ahead
    displacement_mask = joint_mask.copy()
    displacement_mask[0] = False  # ... so t+p is past the end
    inputs = {
        "image_tokens": f(B, cfg.num_cameras, cfg.image_tokens_per_camera, cfg.image_token_width),
        "image_masks": image_masks,
        "ft_history": f(B, h, cfg.ft_channels),
        "joint_state_history": f(B, h, a),
        "joint_effort_history": f(B, h, cfg.effort_channels),
        "history_mask": history_mask,
        "joint_mask": joint_mask,
    }
    targets = {
        "future_ft": f(B, p, cfg.ft_channels),
        "future_effort": f(B, p, cfg.effort_channels),
        "future_mask": future_mask,
        "displacement": f(B, a),
        "displacement_mask": displacement_mask,
    }
    return inputs, targets


@pytest.fixture(scope="module")
def init_params():
    """Encoder + decoder parameters of the tiny preset (parameters do not depend on the compute dtype)."""
    cfg = get_config("tiny")
    return {
        "encoder": params_lib.init_encoder_params(cfg, jax.random.key(0)),
        "decoder": params_lib.init_decoder_params(cfg, jax.random.key(1)),
    }


def _build(dtype, params):
    cfg = get_config("tiny", dtype=dtype)
    enc, dec = PSREncoder(cfg), PredictionDecoder(cfg)
    inputs, targets = make_batch(cfg)

    def capture(mdl, method_name):
        return method_name == "__call__" and (mdl.name in _CAPTURED or (mdl.name or "").startswith("layer_"))

    @jax.jit
    def forward(params, inputs, targets):
        out, state = enc.apply(
            params["encoder"], *[inputs[k] for k in INPUT_KEYS], capture_intermediates=capture, mutable=["intermediates"]
        )
        pred = dec.apply(params["decoder"], out.z, out.z_mask)
        loss, metrics = losses.stage1_loss(pred, targets, out.route_loss, cfg)
        return out, pred, loss, metrics, state["intermediates"]

    return cfg, forward, params, inputs, targets


@pytest.fixture(scope="module")
def f32(init_params):
    return _build("float32", init_params)


@pytest.fixture(scope="module")
def bf16(init_params):
    return _build("bfloat16", init_params)


def _inter(tree, *path):
    for k in path:
        tree = tree[k]
    return tree["__call__"][0]


@pytest.mark.parametrize("which", ["f32", "bf16"])
def test_shapes_and_dtypes_through_every_stage(which, request):
    cfg, forward, params, inputs, targets = request.getfixturevalue(which)
    dt = cfg.compute_dtype
    out, pred, loss, metrics, inter = forward(params, inputs, targets)
    d, q, h, n = cfg.width, cfg.num_visual_slots, cfg.history, cfg.num_tokens
    # tokenizers
    assert _inter(inter, "visual_slots").shape == (B, q, d)
    assert _inter(inter, "ft_tokens").shape == (B, h, d)
    assert _inter(inter, "proprio_tokens").shape == (B, h, d)
    assert all(t.dtype == dt for t in _inter(inter, "embeddings"))
    # layers: modality-independent layers return the 3 streams; fusion layers (z, bottleneck, stats)
    for i in (1, 2):
        streams = _inter(inter, f"layer_{i}_modality")
        assert [s.shape for s in streams] == [(B, q, d), (B, h, d), (B, h, d)]
    for i in (3, 4, 5):
        z, bottleneck, stats = _inter(inter, f"layer_{i}_fusion")
        assert z.shape == (B, n, d) and z.dtype == dt
        assert bottleneck.shape == (B, cfg.num_bottleneck, d)
        assert sorted(stats) == ["ft", "visual"]
    ref_x, _ = _inter(inter, "layer_6_refinement")
    assert ref_x.shape == (B, n, d)
    # encoder output (the fusion layers' values: test_fusion_exchange_matches_a_numpy_reference)
    assert out.z.shape == (6, B, n, d) and out.z.dtype == dt
    assert out.z_mask.shape == (B, n) and out.z_mask.dtype == jnp.bool_
    np.testing.assert_array_equal(
        np.asarray(out.z_mask), np.concatenate([np.ones((B, q), bool), inputs["history_mask"], inputs["history_mask"]], 1)
    )
    assert out.route_loss.shape == () and out.route_loss.dtype == jnp.float32
    # 3 fusion layers x 2 MoE streams, 5 metrics each, + route_loss
    assert len(out.metrics) == 3 * 2 * 5 + 1
    load = out.metrics["moe/layer_4_fusion/visual/expert_load"]
    assert load.shape == (cfg.moe.num_experts,) and load.dtype == jnp.float32
    np.testing.assert_allclose(float(jnp.sum(load)), 1.0, rtol=1e-5)
    # route loss = mean over the 6 MoE layers of (load balance + z-loss)
    per_layer = [
        out.metrics[f"moe/layer_{i}_fusion/{s}/load_balance_loss"] + out.metrics[f"moe/layer_{i}_fusion/{s}/router_z_loss"]
        for i in (3, 4, 5)
        for s in ("visual", "ft")
    ]
    np.testing.assert_allclose(float(out.route_loss), float(np.mean(per_layer)), rtol=1e-5)
    # decoder and loss
    assert pred.future_ft.shape == (B, cfg.horizon, cfg.ft_channels) and pred.future_ft.dtype == jnp.float32
    assert pred.future_effort.shape == (B, cfg.horizon, cfg.effort_channels)
    assert pred.displacement.shape == (B, cfg.action_dim) and pred.displacement.dtype == jnp.float32
    assert loss.shape == () and loss.dtype == jnp.float32 and np.isfinite(float(loss))
    w = cfg.loss
    expected = (
        w.alpha * metrics["mse/ft"] + w.beta * metrics["mse/effort"] + w.gamma * metrics["mse/displacement"]
        + w.delta * metrics["route_loss"]
    )  # fmt: skip
    np.testing.assert_allclose(float(loss), float(expected), rtol=1e-6)
    assert float(metrics["mse/ft"]) > 0.1  # random targets vs an untrained model


# ------------------------------------------------------------------------------------------------
# Eq. (2) in plain numpy: the bottleneck update and the gated write-back of one fusion layer.


def _np_rms(x, scale, eps):
    return x / np.sqrt(np.mean(x * x, -1, keepdims=True) + eps) * (1.0 + scale)


def _np_attention(p, x_q, x_kv, kv_mask):
    """Multi-head attention, masked keys weight 0, a query with no valid key gets 0."""
    q = np.einsum("bsd,dnh->bsnh", x_q, p["q"])
    k = np.einsum("btk,knh->btnh", x_kv, p["k"])
    v = np.einsum("btk,knh->btnh", x_kv, p["v"])
    logits = np.einsum("bsnh,btnh->bnst", q, k) / np.sqrt(q.shape[-1])
    logits = np.where(kv_mask[:, None, None, :], logits, -np.inf)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w = np.where(kv_mask[:, None, None, :], w, 0.0)
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-300) * kv_mask.any(-1)[:, None, None, None]
    return np.einsum("bsnh,nhd->bsd", np.einsum("bnst,btnh->bsnh", w, v), p["o"])


def np_fusion_exchange(p, x, x_mask, b, eps):
    """b~ = b + CA_{b<-x}(b, x, x);  z = x + sigmoid(eta) CA_{x<-b}(x, b~, b~)  (pre-norm on both sides)."""
    x_n, b_n = _np_rms(x, p["x_norm"]["scale"], eps), _np_rms(b, p["b_norm"]["scale"], eps)
    b_tilde = b + _np_attention(p["ca_b_from_x"], b_n, x_n, x_mask)
    bt_n = _np_rms(b_tilde, p["b_tilde_norm"]["scale"], eps)
    g = 1.0 / (1.0 + np.exp(-p["gate"]))
    z = x + g * _np_attention(p["ca_x_from_b"], x_n, bt_n, np.ones(b_tilde.shape[:2], bool))
    return z, b_tilde


def test_fusion_exchange_matches_a_numpy_reference(f32):
    """Layer 4's exchange on the inputs it really receives in the encoder (its streams after their blocks,
    layer 3's b~), with non-trivial norm scales and gate, against Eq. (2) in numpy at 1e-5."""
    from psr_jax.fusion import BottleneckExchange

    cfg, forward, params, inputs, targets = f32
    out, _, _, _, inter = forward(params, inputs, targets)
    layer = "layer_4_fusion"
    x = np.concatenate([np.asarray(_inter(inter, layer, s)[0], np.float64) for s in STREAMS], axis=1)
    x_mask = np.asarray(out.z_mask)
    b_in = np.asarray(_inter(inter, "layer_3_fusion", "exchange")[1], np.float64)
    rng = np.random.default_rng(7)
    p = jax.tree.map(np.asarray, params["encoder"]["params"][layer]["exchange"])
    p = {k: ({"scale": rng.normal(0, 0.3, v["scale"].shape).astype(np.float32)} if k.endswith("_norm") else v)
         for k, v in p.items()}
    p["gate"] = np.float32(-0.8)  # sigmoid(-0.8) = 0.31; eta + 1 would be 0.2
    z, b_tilde = BottleneckExchange(cfg).apply({"params": p}, x.astype(np.float32), x_mask, b_in.astype(np.float32), True)
    p64 = jax.tree.map(lambda a: np.asarray(a, np.float64), p)
    z_ref, b_ref = np_fusion_exchange(p64, x, x_mask, b_in, cfg.norm_eps)
    assert np.abs(z_ref - x).max() > 1e-2 and np.abs(b_ref - b_in).max() > 1e-2  # both branches matter
    np.testing.assert_allclose(np.asarray(b_tilde), b_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(z), z_ref, rtol=1e-5, atol=1e-5)
    # The encoder's own z_4 / carried bottleneck are this exchange's output at its parameters.
    p0 = jax.tree.map(lambda a: np.asarray(a, np.float64), params["encoder"]["params"][layer]["exchange"])
    z0, b0 = np_fusion_exchange(p0, x, x_mask, b_in, cfg.norm_eps)
    np.testing.assert_allclose(np.asarray(out.z[3]), z0, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(_inter(inter, layer, "exchange")[1]), b0, rtol=1e-5, atol=1e-5)


def test_bfloat16_tracks_float32(f32, bf16):
    _, fwd32, params, inputs, targets = f32
    _, fwd16, _, _, _ = bf16
    out32, pred32, loss32, *_ = fwd32(params, inputs, targets)
    out16, pred16, loss16, *_ = fwd16(params, inputs, targets)  # same float32 parameters
    np.testing.assert_allclose(float(loss16), float(loss32), rtol=0.05)
    err = np.abs(np.asarray(pred16.future_ft) - np.asarray(pred32.future_ft)).max()
    assert err < 0.1 * np.abs(np.asarray(pred32.future_ft)).max() + 1e-3


def _run(f32, inputs=None, targets=None):
    _, forward, params, base_inputs, base_targets = f32
    out, pred, loss, _, _ = forward(params, inputs or base_inputs, targets or base_targets)
    return np.asarray(out.z), np.asarray(pred.future_ft), np.asarray(pred.displacement), float(loss), float(out.route_loss)


def _same(a, b):
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def _differs(a, b):
    return not np.array_equal(a[0], b[0]) and not np.array_equal(a[1], b[1]) and a[3] != b[3]


def _perturbed(inputs, key, index, value=5.0):
    new = {k: np.array(v) for k, v in inputs.items()}
    new[key][index] += value
    return new


def test_masked_camera_changes_nothing_unmasked_camera_changes_outputs(f32):
    base = _run(f32)
    inputs = f32[3]
    assert not inputs["image_masks"][2, 1]
    _same(base, _run(f32, _perturbed(inputs, "image_tokens", (2, 1))))
    nan_inputs = {k: np.array(v) for k, v in inputs.items()}
    nan_inputs["image_tokens"][2, 1] = np.nan
    _same(base, _run(f32, nan_inputs))
    assert _differs(base, _run(f32, _perturbed(inputs, "image_tokens", (2, 0))))
    # every camera of example 0 masked: its slots are the learned queries, whatever the images hold
    blind = {k: np.array(v) for k, v in inputs.items()}
    blind["image_masks"][0] = False
    blind_out = _run(f32, blind)
    assert np.isfinite(blind_out[0]).all()
    blind["image_tokens"][0] = np.nan
    _same(blind_out, _run(f32, blind))


@pytest.mark.parametrize("key", ["ft_history", "joint_state_history", "joint_effort_history"])
def test_masked_history_frame_changes_nothing_unmasked_frame_changes_outputs(f32, key):
    base = _run(f32)
    inputs = f32[3]
    assert not inputs["history_mask"][1, :2].any()
    _same(base, _run(f32, _perturbed(inputs, key, (1, slice(0, 2)))))
    assert _differs(base, _run(f32, _perturbed(inputs, key, (1, 3))))


def test_padded_joint_dims_change_nothing(f32):
    base = _run(f32)
    inputs = f32[3]
    _same(base, _run(f32, _perturbed(inputs, "joint_state_history", (slice(None), slice(None), slice(7, None)))))
    assert _differs(base, _run(f32, _perturbed(inputs, "joint_state_history", (0, -1, 3))))


@pytest.mark.parametrize(
    ("key", "masked", "valid"),
    [
        ("future_ft", (0, slice(6, None)), (0, 2)),
        ("future_effort", (0, slice(6, None)), (1, 9)),
        ("displacement", (0,), (1, 3)),
        ("displacement", (1, slice(7, None)), (2, 0)),
    ],
)
def test_padded_target_changes_neither_outputs_nor_loss(f32, key, masked, valid):
    base = _run(f32)
    targets = f32[4]
    _same(base, _run(f32, targets=_perturbed(targets, key, masked)))
    changed = _run(f32, targets=_perturbed(targets, key, valid))
    np.testing.assert_array_equal(changed[0], base[0])  # targets never reach the model
    assert changed[3] != base[3]


def test_examples_are_independent_of_the_rest_of_the_batch(f32):
    # MoE routing groups are per example: example 0's z cannot depend on example 2's inputs.
    base = _run(f32)
    inputs = f32[3]
    changed = _run(f32, _perturbed(inputs, "ft_history", (2,), 3.0))
    np.testing.assert_array_equal(changed[0][:, :2], base[0][:, :2])
    assert not np.array_equal(changed[0][:, 2], base[0][:, 2])


def test_route_loss_ignores_masked_tokens(f32):
    base = _run(f32)
    inputs = f32[3]
    assert _run(f32, _perturbed(inputs, "ft_history", (1, 0), 100.0))[4] == base[4]
    assert _run(f32, _perturbed(inputs, "ft_history", (1, 4), 100.0))[4] != base[4]


def test_z_order_is_visual_ft_proprio():
    assert STREAMS == ("visual", "ft", "proprio")
    cfg = get_config("tiny")
    assert cfg.stream_sizes == (cfg.num_visual_slots, cfg.history, cfg.history)
    assert cfg.num_tokens == sum(cfg.stream_sizes)


@pytest.mark.parametrize(
    ("key", "shape", "dtype", "message"),
    [
        ("ft_history", (B, 6, 5), np.float32, r"ft_history: expected float\[B=3, h=6, C_ft=12\], got float32\[3, 6, 5\]"),
        ("history_mask", (B, 6), np.float32, r"history_mask: expected bool\[B=3, h=6\], got float32\[3, 6\]"),
        ("image_tokens", (B, 2, 256, 64), np.float32, r"image_tokens: expected float\[B=3, N_cam=3, T_img=256, W_img=64\]"),
        ("joint_mask", (7,), bool, r"joint_mask: expected bool\[A=32\], got bool\[7\]"),
    ],
)
def test_bad_inputs_name_key_expected_and_actual(key, shape, dtype, message):
    cfg = get_config("tiny")
    inputs, _ = make_batch(cfg)
    inputs[key] = np.zeros(shape, dtype)
    with pytest.raises(ValueError, match=message):
        PSREncoder(cfg).init(jax.random.key(0), *[inputs[k] for k in INPUT_KEYS])


def test_joint_mask_may_be_shared_across_the_batch():
    cfg = get_config("tiny")
    specs = list(params_lib.encoder_input_specs(cfg, B))
    specs[-1] = jax.ShapeDtypeStruct((cfg.action_dim,), jnp.bool_)
    out = jax.eval_shape(lambda *a: PSREncoder(cfg).init_with_output(jax.random.key(0), *a)[0], *specs)
    assert out.z.shape == (cfg.num_layers, B, cfg.num_tokens, cfg.width)
