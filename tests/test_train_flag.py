"""`train=True` in both stage losses: openpi's image augmentation and the config's dropout, each from its
own key derived from the step key; evaluation (`train=False`) is deterministic (issue 12 item 2)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from test_psr_vla import make_inputs

from openpi_bridge.observation import preprocess_observation
from psr_jax import partition
from psr_jax.psr_vla import PSRVLA, augmentation_key, dropout_key
from psr_jax.vla_parity import perturb_injection

K1, K2 = jax.random.key(1), jax.random.key(2)


@pytest.fixture(scope="module")
def setup(small_psr_vla):
    model, params = small_psr_vla  # make_model() at init from key 0 (conftest's, shared with test_psr_vla.py)
    dropout_model = PSRVLA(model.config.replace(psr=model.config.psr.replace(dropout=0.3)), remat=False)
    # A fresh pi0.5 has zero-initialised parts (SigLIP head, adaRMS) that hide the images from its loss:
    # random pi0.5 weights, as the parity fixtures use.
    rng = np.random.RandomState(0)
    params = {k: jax.tree.map(lambda a: (0.2 * rng.standard_normal(a.shape)).astype(np.float32), v)
              if k in partition.PI05_KEYS else v for k, v in params.items()}
    obs, sensors, targets, actions = make_inputs(model)

    def losses(m):
        s1 = jax.jit(lambda p, rng, train: m.stage1_loss(p, obs, sensors, targets, rng=rng, train=train)[0],
                     static_argnums=2)
        s2 = jax.jit(lambda p, rng, train: m.stage2_loss(p, rng, obs, sensors, actions, train=train), static_argnums=2)
        return s1, s2

    return dict(model=model, params=params, obs=obs, sensors=sensors, actions=actions, plain=losses(model),
                dropout=losses(dropout_model))


def test_augmented_images_depend_on_the_step_key(setup):
    model, obs = setup["model"], setup["obs"]
    # Compiled (op by op, the augmentation compiles each of its ops): one program for both keys.
    augment = jax.jit(lambda k: preprocess_observation(obs, model.config.pi05, rng=augmentation_key(k), train=True))
    aug = [augment(k) for k in (K1, K2)]
    plain = jax.jit(lambda: preprocess_observation(obs, model.config.pi05))()
    for cam in model.config.pi05.image_keys:
        assert not np.allclose(aug[0].images[cam], aug[1].images[cam]), cam
        assert not np.allclose(aug[0].images[cam], plain.images[cam]), cam
    assert not np.array_equal(jax.random.key_data(augmentation_key(K1)), jax.random.key_data(dropout_key(K1)))


def test_stage1_train_flag(setup):
    params = setup["params"]
    s1, _ = setup["plain"]
    s1_drop, _ = setup["dropout"]
    evals = [float(s1(params, k, False)) for k in (K1, K2)]
    assert evals[0] == evals[1]
    # ... and equal to the loss without any key (one compiled forward: op by op it compiles each op).
    no_rng = jax.jit(lambda p: setup["model"].stage1_loss(p, setup["obs"], setup["sensors"], make_inputs(setup["model"])[2])[0])
    np.testing.assert_allclose(evals[0], float(no_rng(params)), rtol=1e-6)
    trains = [float(s1(params, k, True)) for k in (K1, K2)]
    assert trains[0] != trains[1] and trains[0] != evals[0]  # augmentation (tiny preset: dropout 0)
    assert float(s1(params, K1, True)) == trains[0]  # a pure function of the key
    # Dropout 0.3: off in evaluation, on in training with the same augmentation key.
    assert float(s1_drop(params, K1, False)) == evals[0]
    assert float(s1_drop(params, K1, True)) != trains[0]
    with pytest.raises(ValueError, match="needs the step key rng"):
        setup["model"].stage1_loss(params, setup["obs"], setup["sensors"], make_inputs(setup["model"])[2], train=True)


def test_stage2_train_flag_is_openpis_compute_loss_train(setup):
    model, params, obs, sensors, actions = (setup[k] for k in ("model", "params", "obs", "sensors", "actions"))
    _, s2 = setup["plain"]
    _, s2_drop = setup["dropout"]
    ev = np.asarray(s2(params, K1, False))
    tr = np.asarray(s2(params, K1, True))
    assert not np.allclose(ev, tr)
    np.testing.assert_array_equal(np.asarray(s2(params, K1, False)), ev)
    # With dropout 0 the training loss is openpi's compute_loss(train=True) through the injections exactly.
    want = jax.jit(lambda p: model.pi05.compute_loss(p, K1, obs, actions, hook_factory=model.hook_factory(p, sensors),
                                                     hook_layers=model.sites.layers, train=True))(params)
    np.testing.assert_allclose(tr, np.asarray(want), rtol=1e-6, atol=1e-7)
    # Encoder dropout reaches the loss once the injections are non-zero (they start at zero: identity).
    bumped = perturb_injection(params)
    assert not np.allclose(np.asarray(s2_drop(bumped, K1, True)), np.asarray(s2(bumped, K1, True)))


def test_residual_decoder_is_wired_into_stage1(setup):
    """With DecoderConfig.residual a fresh PSR-VLA's Stage-1 F/T and effort errors are persistence's."""
    from psr_jax import losses

    model = setup["model"]
    psr = model.config.psr
    res = PSRVLA(model.config.replace(psr=psr.replace(decoder=psr.decoder.__class__(
        **{**psr.decoder.__dict__, "residual": True}))), remat=False)
    # A fresh residual decoder on the shared (fresh) encoder and injections: the decoder is what differs, and
    # compiling only its init (the rest is dead code, dropped before XLA) spares compiling the encoder's.
    decoder = jax.jit(lambda k: res.init_psr(k)["psr_decoder"])(jax.random.key(0))
    params = {**setup["params"], "psr_decoder": decoder}
    _, targets = make_inputs(model)[1:3]
    sensors = setup["sensors"]
    _, metrics = jax.jit(lambda p: res.stage1_loss(p, setup["obs"], sensors, targets))(params)
    want = jax.jit(lambda: losses.prediction_mse(losses.persistence_baseline(  # one compile, not one per op
        sensors.ft_history, sensors.joint_effort_history, sensors.history_mask, psr.horizon,
        np.zeros((2, psr.action_dim), np.float32)), targets))()
    np.testing.assert_allclose(float(metrics["mse/ft"]), float(want["ft"]), rtol=1e-6)
    np.testing.assert_allclose(float(metrics["mse/effort"]), float(want["effort"]), rtol=1e-6)
