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
    return dict(model=model, dropout_model=dropout_model, params=params, obs=obs, sensors=sensors,
                targets=targets, actions=actions)


def one_program(losses, params):
    """`losses(params, k1, k2) -> {name: loss}` compiled as one program and run twice on `params` (the second
    run shows each loss is a pure function of its inputs). Every loss a test compares is one output of that
    program: the models share their kernels, and XLA compiles a program's distinct kernels once, so one
    program of all of them compiles in a fraction of the time of one program per loss (test_train_flag.py
    compiled seven)."""
    f = jax.jit(losses)
    return [jax.tree.map(np.asarray, f(params, K1, K2)) for _ in range(2)]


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
    model, dropout_model, obs, sensors, targets = (setup[k] for k in ("model", "dropout_model", "obs", "sensors",
                                                                      "targets"))

    def losses(p, k1, k2):
        s1 = lambda m, k, train: m.stage1_loss(p, obs, sensors, targets, rng=k, train=train)[0]  # noqa: E731
        return {"eval": [s1(model, k1, False), s1(model, k2, False)],
                "no_rng": model.stage1_loss(p, obs, sensors, targets)[0],  # the loss without any key
                "train": [s1(model, k1, True), s1(model, k2, True)],
                "drop_eval": s1(dropout_model, k1, False), "drop_train": s1(dropout_model, k1, True)}

    got, again = one_program(losses, setup["params"])
    evals, trains = [float(x) for x in got["eval"]], [float(x) for x in got["train"]]
    assert evals[0] == evals[1]
    np.testing.assert_allclose(evals[0], float(got["no_rng"]), rtol=1e-6)
    assert trains[0] != trains[1] and trains[0] != evals[0]  # augmentation (tiny preset: dropout 0)
    assert float(again["train"][0]) == trains[0]  # a pure function of the key
    # Dropout 0.3: off in evaluation, on in training with the same augmentation key.
    assert float(got["drop_eval"]) == evals[0]
    assert float(got["drop_train"]) != trains[0]
    with pytest.raises(ValueError, match="needs the step key rng"):
        model.stage1_loss(setup["params"], obs, sensors, targets, train=True)


def test_stage2_train_flag_is_openpis_compute_loss_train(setup):
    model, dropout_model, obs, sensors, actions = (setup[k] for k in ("model", "dropout_model", "obs", "sensors",
                                                                      "actions"))

    def losses(p, k1, k2):
        s2 = lambda m, p, train: m.stage2_loss(p, k1, obs, sensors, actions, train=train)  # noqa: E731
        bumped = perturb_injection(p)
        return {"eval": s2(model, p, False), "train": s2(model, p, True),
                # With dropout 0 the training loss is openpi's compute_loss(train=True) through the injections.
                "openpi": model.pi05.compute_loss(p, k1, obs, actions, hook_factory=model.hook_factory(p, sensors),
                                                  hook_layers=model.sites.layers, train=True),
                "bumped_train": s2(model, bumped, True), "bumped_drop_train": s2(dropout_model, bumped, True)}

    got, again = one_program(losses, setup["params"])
    assert not np.allclose(got["eval"], got["train"])
    np.testing.assert_array_equal(again["eval"], got["eval"])
    np.testing.assert_allclose(got["train"], got["openpi"], rtol=1e-6, atol=1e-7)
    # Encoder dropout reaches the loss once the injections are non-zero (they start at zero: identity).
    assert not np.allclose(got["bumped_drop_train"], got["bumped_train"])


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
    sensors, targets = setup["sensors"], setup["targets"]
    _, metrics = jax.jit(lambda p: res.stage1_loss(p, setup["obs"], sensors, targets))(params)
    want = jax.jit(lambda: losses.prediction_mse(losses.persistence_baseline(  # one compile, not one per op
        sensors.ft_history, sensors.joint_effort_history, sensors.history_mask, psr.horizon,
        np.zeros((2, psr.action_dim), np.float32)), targets))()
    np.testing.assert_allclose(float(metrics["mse/ft"]), float(want["ft"]), rtol=1e-6)
    np.testing.assert_allclose(float(metrics["mse/effort"]), float(want["effort"]), rtol=1e-6)
