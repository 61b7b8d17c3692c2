"""Channel and stream masks (`ft_mask`, `effort_mask`): padded or missing F/T and effort channels change
neither the encoder output nor the Stage-1 loss, bit for bit, whatever they hold (as masked frames).

Example 0 has one wrist sensor (F/T channels 6..11 padded) and the sim's 14 efforts under 20; example 1
has no F/T at all (the whole stream masked) and no efforts; example 2 has every channel.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from openpi_bridge.norm_stats import compute_norm_stats
from psr_jax import losses
from psr_jax import params as params_lib
from psr_jax.config import get_config
from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import WindowConfig, prepare_episode, sensor_window
from psr_jax.decoder import PredictionDecoder
from psr_jax.encoder import PSREncoder

B = 3
INPUT_KEYS = ("image_tokens", "image_masks", "ft_history", "joint_state_history", "joint_effort_history",
              "history_mask", "joint_mask")


def make_batch(cfg, seed=0):
    rng = np.random.default_rng(seed)
    f = lambda *s: rng.normal(size=s).astype(np.float32)  # noqa: E731
    h, p, a, c_ft, c_eff = cfg.history, cfg.horizon, cfg.action_dim, cfg.ft_channels, cfg.effort_channels
    ft_mask = np.ones((B, c_ft), bool)
    ft_mask[0, 6:] = False
    ft_mask[1] = False
    effort_mask = np.ones((B, c_eff), bool)
    effort_mask[0, 14:] = False
    effort_mask[1] = False
    history_mask = np.ones((B, h), bool)
    history_mask[2, :1] = False
    joint_mask = np.zeros((B, a), bool)
    joint_mask[:, :7] = True
    inputs = {
        "image_tokens": f(B, cfg.num_cameras, cfg.image_tokens_per_camera, cfg.image_token_width),
        "image_masks": np.ones((B, cfg.num_cameras), bool),
        "ft_history": f(B, h, c_ft), "joint_state_history": f(B, h, a), "joint_effort_history": f(B, h, c_eff),
        "history_mask": history_mask, "joint_mask": joint_mask, "ft_mask": ft_mask, "effort_mask": effort_mask,
    }
    targets = {
        "future_ft": f(B, p, c_ft), "future_effort": f(B, p, c_eff), "future_mask": np.ones((B, p), bool),
        "displacement": f(B, a), "displacement_mask": joint_mask.copy(), "ft_mask": ft_mask, "effort_mask": effort_mask,
    }
    return inputs, targets


@pytest.fixture(scope="module")
def model(random_params):
    cfg = get_config("tiny")
    enc, dec = PSREncoder(cfg), PredictionDecoder(cfg)
    # The masks must hold for any parameters: random ones (no init to compile), the init's variable trees.
    key = jax.random.key(0)
    params = {"encoder": random_params(jax.eval_shape(lambda k: params_lib.init_encoder_params(cfg, k), key), 0),
              "decoder": random_params(jax.eval_shape(lambda k: params_lib.init_decoder_params(cfg, k), key), 1)}

    @jax.jit
    def forward(params, inputs, targets):
        out = enc.apply(params["encoder"], *[inputs[k] for k in INPUT_KEYS],
                        ft_mask=inputs.get("ft_mask"), effort_mask=inputs.get("effort_mask"))
        pred = dec.apply(params["decoder"], out.z, out.z_mask)
        loss, metrics = losses.stage1_loss(pred, targets, out.route_loss, cfg)
        return out.z, out.z_mask, pred, loss, metrics

    inputs, targets = make_batch(cfg)
    return cfg, forward, params, inputs, targets


def _run(model, inputs=None, targets=None):
    _, forward, params, base_inputs, base_targets = model
    z, z_mask, pred, loss, metrics = forward(params, inputs or base_inputs, targets or base_targets)
    return (np.asarray(z), np.asarray(z_mask), np.asarray(pred.future_ft), np.asarray(pred.future_effort),
            float(loss), {k: float(v) for k, v in metrics.items()})


def _same(a, b):
    for x, y in zip(a[:5], b[:5], strict=True):
        np.testing.assert_array_equal(x, y)
    assert a[5] == b[5]


def _garbage(tree, key, index, nan=False):
    new = {k: np.array(v) for k, v in tree.items()}
    new[key][index] = np.nan if nan else new[key][index] * 1e3 + 77.0
    return new


@pytest.mark.parametrize("nan", [False, True])
@pytest.mark.parametrize(("key", "index"), [
    ("ft_history", (0, slice(None), slice(6, None))),  # one-arm example: the absent sensor's channels
    ("ft_history", (1,)),  # no F/T stream at all
    ("joint_effort_history", (0, slice(None), slice(14, None))),  # sim: 14 real of the paper's 20
    ("joint_effort_history", (1,)),  # no efforts
])
def test_masked_input_channels_change_nothing(model, key, index, nan):
    base = _run(model)
    _same(base, _run(model, _garbage(model[3], key, index, nan)))


@pytest.mark.parametrize("nan", [False, True])
@pytest.mark.parametrize(("key", "index"), [
    ("future_ft", (0, slice(None), slice(6, None))),
    ("future_ft", (1,)),
    ("future_effort", (0, slice(None), slice(14, None))),
    ("future_effort", (1,)),
])
def test_masked_target_channels_change_nothing(model, key, index, nan):
    base = _run(model)
    _same(base, _run(model, targets=_garbage(model[4], key, index, nan)))


@pytest.mark.parametrize(("key", "index"), [
    ("ft_history", (0, -1, 5)), ("joint_effort_history", (0, -1, 13)), ("ft_history", (2, -1, 11)),
])
def test_real_input_channels_do_change_outputs(model, key, index):
    base, changed = _run(model), _run(model, _garbage(model[3], key, index))
    assert not np.array_equal(base[0][:, index[0]], changed[0][:, index[0]]) and base[4] != changed[4]


@pytest.mark.parametrize(("key", "index"), [("future_ft", (0, 2, 5)), ("future_effort", (0, 2, 13))])
def test_real_target_channels_do_change_the_loss(model, key, index):
    assert _run(model)[4] != _run(model, targets=_garbage(model[4], key, index))[4]


def test_missing_ft_stream_masks_its_tokens_and_loss_counts_real_channels(model):
    cfg, _, _, inputs, targets = model
    _, z_mask, pred_ft, pred_eff, _, metrics = _run(model)
    q, h = cfg.num_visual_slots, cfg.history
    np.testing.assert_array_equal(z_mask[1, q:q + h], False)  # example 1: no F/T token is a key
    np.testing.assert_array_equal(z_mask[0, q:q + h], inputs["history_mask"][0])
    np.testing.assert_array_equal(z_mask[:, q + h:], inputs["history_mask"])  # proprio tokens unchanged
    # Eq. (1)'s L_ft / L_eff are means over the real channels only (computed here independently)
    for name, pred, key, mask_key in (("ft", pred_ft, "future_ft", "ft_mask"), ("effort", pred_eff, "future_effort", "effort_mask")):
        m = targets["future_mask"][:, :, None] & targets[mask_key][:, None, :]
        err = (pred.astype(np.float64) - targets[key]) ** 2
        np.testing.assert_allclose(metrics[f"mse/{name}"], err[m].mean(), rtol=1e-5)


def test_no_channel_masks_is_every_channel_real(model):
    inputs = {k: v for k, v in model[3].items() if k not in ("ft_mask", "effort_mask")}
    targets = {k: v for k, v in model[4].items() if k not in ("ft_mask", "effort_mask")}
    ones_in = inputs | {"ft_mask": np.ones_like(model[3]["ft_mask"]), "effort_mask": np.ones_like(model[3]["effort_mask"])}
    ones_tg = targets | {"ft_mask": ones_in["ft_mask"], "effort_mask": ones_in["effort_mask"]}
    _same(_run(model, inputs, targets), _run(model, ones_in, ones_tg))


def test_windows_carry_channel_masks_sim_14_of_20_efforts():
    ep = synthetic_episode("plug_insertion", 0, 12, joint_dim=14)  # 14 efforts, as the sim suite's
    norm = TaskNormalizer({ep.task: {k: compute_norm_stats(getattr(ep, f)) for f, k in NORM_KEYS.items()}})
    norm = norm.with_displacement_stats([ep], 4)  # the displacement target's own stats for p = 4
    cfg = WindowConfig(history=3, action_horizon=4, prediction_horizon=4, action_dim=16, effort_dim=20, ft_dim=12,
                       image_size=(8, 8))
    w = sensor_window(prepare_episode(ep, norm, cfg), 5, cfg)
    np.testing.assert_array_equal(w["effort_mask"], np.arange(20) < 14)
    np.testing.assert_array_equal(w["ft_mask"], np.ones(12, bool))
    np.testing.assert_array_equal(w["joint_effort_history"][:, 14:], 0)
