"""Stage 1 learns: a tiny PSR encoder + decoder trained on damped springs beats the persistence baseline.

Each example is a damped oscillator x(t) = a exp(-zeta w t) cos(w_d t + phi) with random frequency,
damping, amplitude and phase. F/T and joint effort are fixed linear read-outs of (x, dx/dt) (effort with
sensor noise), the 7 real joint states follow x, the rest of the action dims are padding. From h = 6
observed frames the next p = 10 frames are determined, but they differ a lot from the last observed one
(the period is 12-24 frames), so copying the last frame (persistence) is a poor forecast.
"""

from __future__ import annotations

import time

import jax
import numpy as np
import optax

from psr_jax import losses
from psr_jax import params as params_lib
from psr_jax.config import get_config
from psr_jax.decoder import PredictionDecoder
from psr_jax.encoder import PSREncoder

JOINTS = 7
STEPS = 200
BATCH = 16


def spring_batch(rng: np.random.Generator, cfg, batch: int, readout: dict[str, np.ndarray]):
    h, p, a = cfg.history, cfg.horizon, cfg.action_dim
    t = np.arange(h + p, dtype=np.float64)[None, :]
    w = rng.uniform(2 * np.pi / 24, 2 * np.pi / 12, (batch, 1))
    zeta = rng.uniform(0.0, 0.08, (batch, 1))
    amp = rng.uniform(0.5, 1.2, (batch, 1))
    phi = rng.uniform(0, 2 * np.pi, (batch, 1))
    wd = w * np.sqrt(1 - zeta**2)
    env = amp * np.exp(-zeta * w * t)
    x = env * np.cos(wd * t + phi)
    v = env * (-zeta * w * np.cos(wd * t + phi) - wd * np.sin(wd * t + phi)) / w  # dx/dt in units of w
    basis = np.stack([x, v], axis=-1)  # [b, h+p, 2]
    ft = basis @ readout["ft"]
    effort = basis @ readout["effort"] + 0.02 * rng.normal(size=(batch, h + p, cfg.effort_channels))
    state = np.zeros((batch, h + p, a))
    state[..., :JOINTS] = x[..., None] * readout["joints"] + readout["offsets"]
    history_mask = np.ones((batch, h), bool)
    starts = rng.integers(0, 3, batch) * (rng.random(batch) < 0.25)  # a quarter start 1-2 frames in
    history_mask &= np.arange(h)[None, :] >= starts[:, None]
    joint_mask = np.zeros((batch, a), bool)
    joint_mask[:, :JOINTS] = True
    f32 = lambda z: z.astype(np.float32)  # noqa: E731
    inputs = {
        "image_tokens": readout["images"][:batch],
        "image_masks": np.ones((batch, cfg.num_cameras), bool),
        "ft_history": f32(ft[:, :h]),
        "joint_state_history": f32(state[:, :h]),
        "joint_effort_history": f32(effort[:, :h]),
        "history_mask": history_mask,
        "joint_mask": joint_mask,
    }
    targets = {
        "future_ft": f32(ft[:, h:]),
        "future_effort": f32(effort[:, h:]),
        "future_mask": np.ones((batch, p), bool),
        "displacement": f32(np.where(joint_mask, state[:, -1] - state[:, h - 1], 0.0)),
        "displacement_mask": joint_mask,
    }
    return inputs, targets


def test_tiny_psr_beats_persistence_on_damped_springs():
    cfg = get_config("tiny")
    enc, dec = PSREncoder(cfg), PredictionDecoder(cfg)
    keys = ("image_tokens", "image_masks", "ft_history", "joint_state_history", "joint_effort_history",
            "history_mask", "joint_mask")  # fmt: skip
    readout_rng = np.random.default_rng(123)
    readout = {
        "ft": readout_rng.normal(size=(2, cfg.ft_channels)) * 0.7,
        "effort": readout_rng.normal(size=(2, cfg.effort_channels)) * 0.7,
        "joints": readout_rng.uniform(0.3, 1.0, JOINTS),
        "offsets": readout_rng.normal(size=JOINTS) * 0.2,
        # The springs are not visible: every batch reuses the same noise images (drawn once, cheaply).
        "images": readout_rng.normal(
            size=(128, cfg.num_cameras, cfg.image_tokens_per_camera, cfg.image_token_width)
        ).astype(np.float32),
    }
    data_rng = np.random.default_rng(0)
    eval_inputs, eval_targets = spring_batch(np.random.default_rng(999), cfg, 128, readout)

    def predict(params, inputs):
        out = enc.apply(params["encoder"], *[inputs[k] for k in keys])
        return dec.apply(params["decoder"], out.z, out.z_mask), out

    def loss_fn(params, inputs, targets):
        pred, out = predict(params, inputs)
        return losses.stage1_loss(pred, targets, out.route_loss, cfg)

    schedule = optax.warmup_cosine_decay_schedule(0.0, 3e-3, 30, STEPS, 3e-4)
    tx = optax.adamw(schedule, weight_decay=1e-4)

    @jax.jit
    def train_step(params, opt_state, inputs, targets):
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, inputs, targets)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics, grads

    @jax.jit
    def evaluate(params, inputs, targets):
        pred, _ = predict(params, inputs)
        return losses.prediction_mse(pred, targets)

    inputs, targets = spring_batch(data_rng, cfg, BATCH, readout)
    params = {
        "encoder": params_lib.init_encoder_params(cfg, jax.random.key(0)),
        "decoder": params_lib.init_decoder_params(cfg, jax.random.key(1)),
    }
    opt_state = tx.init(params)
    first_loss = None
    for step in range(STEPS):
        params, opt_state, metrics, grads = train_step(params, opt_state, inputs, targets)
        if step == 0:
            start = time.perf_counter()  # after the compile
            first_loss = float(metrics["loss"])
            # every parameter leaf of encoder and decoder receives a gradient
            dead = [
                jax.tree_util.keystr(path)
                for path, g in jax.tree_util.tree_leaves_with_path(grads)
                if not np.any(np.asarray(g) != 0)
            ]
            assert not dead, f"parameters without gradient: {dead}"
        inputs, targets = spring_batch(data_rng, cfg, BATCH, readout)
    elapsed = time.perf_counter() - start

    model = {k: float(v) for k, v in evaluate(params, eval_inputs, eval_targets).items()}
    base_pred = losses.persistence_baseline(
        eval_inputs["ft_history"], eval_inputs["joint_effort_history"], eval_inputs["history_mask"],
        cfg.horizon, np.zeros_like(eval_targets["displacement"]),  # raw displacement here: zero is 0
    )  # fmt: skip
    base = {k: float(v) for k, v in losses.prediction_mse(base_pred, eval_targets).items()}
    print(f"\nfirst loss {first_loss:.4f} -> last {float(metrics['loss']):.4f} in {elapsed:.1f}s ({STEPS - 1} steps after the first); "
          f"model {model} vs persistence {base}")  # fmt: skip
    assert float(metrics["loss"]) < 0.5 * first_loss
    # A clear margin on every target: under 30% of persistence's error (observed: ~2-4%).
    assert model["ft"] < 0.3 * base["ft"], (model, base)
    assert model["effort"] < 0.3 * base["effort"], (model, base)
    assert model["displacement"] < 0.3 * base["displacement"], (model, base)
