"""The baselines beside PSR-VLA (issue 9): identity at init on the openpi fixture, parameter groups before
and after an optimizer step, gradients reaching the new parameters, ForceVLA's top-1-of-4 and ForceVLA2's
top-1-of-3 routing, the head computed once per `sample_actions`, and named errors for bad inputs."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import FIXTURES
from test_psr_vla import SHARED_DEPTH, _count_calls, make_inputs, small_pi05

from openpi_bridge.batched_random import batched_random
from openpi_bridge.checkpoint import load_params
from openpi_bridge.parity import TOLERANCE, compare, load_fixture
from psr_jax import moe, partition
from psr_jax.methods import METHODS, get_method, method_from_dict, method_to_dict, stage2_loss_and_metrics
from psr_jax.methods.forcevla import FVLMoEConfig, expert_capacity, num_groups
from psr_jax.methods.forcevla2 import CrossScaleConfig
from psr_jax.psr_vla import PSRVLA, SensorHistory, tiny_config_for
from psr_jax.vla_parity import random_sensors

BASELINES = ("pi05", "forcevla", "forcevla2")
NEW_KEYS = {"pi05": set(), "forcevla": {"forcevla"}, "forcevla2": {"forcevla2"}}


@pytest.fixture(scope="module")
def vla():
    # The shallow small pi0.5 of test_psr_vla.py: the heads sit on the expert's output, none of the checks
    # here depends on the depth.
    return tiny_config_for(small_pi05(SHARED_DEPTH))


@pytest.fixture(scope="module")
def inputs(vla):
    return make_inputs(PSRVLA(vla, remat=False))


def test_registry(vla):
    assert METHODS == ("pi05", "forcevla", "forcevla2", "psr_vla")
    assert isinstance(get_method("psr_vla", vla), PSRVLA)
    with pytest.raises(ValueError, match="unknown method 'forcvla'.*Did you mean 'forcevla'"):
        get_method("forcvla", vla)
    # ForceVLA's constants exactly as its code sets them; ForceVLA2's Top-1 of three from the paper.
    fv = get_method("forcevla", vla).config.head
    assert (fv.num_experts, fv.top_k, fv.max_group_size, fv.capacity_factor, fv.min_expert_capacity) == (4, 1, 16, 1.0, 4)
    fv2 = get_method("forcevla2", vla).config.head
    assert (fv2.num_experts, fv2.top_k) == (3, 1)
    assert get_method("forcevla2", vla).config.scales == (1, 2, 6)  # h = 6: now, last third, all


def test_config_json_roundtrip(vla):
    """A saved policy's manifest names its method and config; loading rebuilds the same model."""
    import json

    for name in METHODS:
        head = {"forcevla": {"out_init": "zeros"}, "forcevla2": {"scales": (1, 3, 6)}}.get(name, {})
        model = get_method(name, vla, **head)
        back = method_from_dict(json.loads(json.dumps(method_to_dict(model))))
        assert type(back) is type(model) and back.config == model.config, name
    d = method_to_dict(get_method("forcevla", vla))
    with pytest.raises(ValueError, match="unknown keys \\['expert_count'\\]"):
        method_from_dict({**d, "config": {**d["config"], "head": {**d["config"]["head"], "expert_count": 4}}})
    with pytest.raises(ValueError, match="unknown method 'force'"):
        method_from_dict({**d, "method": "force"})


def test_forcevla_groups_and_capacity():
    """flaxformer's group rule at ForceVLA's pi0 prefix (816 tokens + the force token)."""
    assert num_groups(32 * 817, 16, 4) == 3268  # groups of 8 tokens
    assert num_groups(2 * 817, 16, 4) == 2 * 817  # no multiple of 4 divides 1634: one token per group
    assert num_groups(64, 16, 4) == 4
    cfg = FVLMoEConfig()
    assert expert_capacity(8, cfg) == 4 and expert_capacity(16, cfg) == 4 and expert_capacity(40, cfg) == 10


def test_route_options_hand_example():
    """Top-1 of 2 experts, capacity 1, one group of 3 tokens: token order vs batch-prioritized routing."""
    probs = np.array([[[0.6, 0.4], [0.9, 0.1], [0.3, 0.7]]], np.float32)
    logits = jnp.log(probs)
    mask = jnp.ones((1, 3), bool)
    plain = moe.route(logits, mask, 1, 1)
    np.testing.assert_array_equal(np.asarray(plain.kept[0, :, 0]), [True, False, True])  # t0 first to e0
    np.testing.assert_allclose(np.asarray(plain.gate[0, :, 0]), [1.0, 1.0, 1.0])  # renormalised top-1
    bpr = moe.route(logits, mask, 1, 1, renormalize=False, confidence_priority=True)
    np.testing.assert_array_equal(np.asarray(bpr.kept[0, :, 0]), [False, True, True])  # t1 (0.9) claims e0
    np.testing.assert_array_equal(np.asarray(bpr.position[0, :, 0]), [1, 0, 0])
    np.testing.assert_allclose(np.asarray(bpr.gate[0, :, 0]), [0.6, 0.9, 0.7], rtol=1e-6)


@pytest.fixture(scope="module")
def fixture_outputs():
    """Velocity and sampled actions of each baseline at init on the fixture's pi0.5 weights: both heads'
    inits in one compiled program, both baselines' outputs in another (they share pi0.5's kernels, which XLA
    compiles once per program)."""
    fx = load_fixture(FIXTURES / "openpi_pi05_tiny_a")
    vla = tiny_config_for(fx.config)
    obs, ref = fx.observation(), fx.reference
    sensors = random_sensors(PSRVLA(vla), obs.batch_size)
    # (plain pi0.5 is `Pi05` itself, whose parity tests/test_parity.py covers; test_identity_vs_pi05 below)
    models = {"forcevla": get_method("forcevla", vla, out_init="zeros"), "forcevla2": get_method("forcevla2", vla)}
    pi05_params = load_params(fx.root / "params", models["forcevla"].pi05.abstract_params(), dtype=jnp.float32)
    params = jax.jit(lambda key, p: {n: m.init(key, p) for n, m in models.items()})(jax.random.key(0), pi05_params)

    @jax.jit
    def run(params):
        return {n: (m.velocity(params[n], obs, sensors, ref["x_t"], ref["time"]),
                    m.sample_actions(params[n], jax.random.key(0), obs, sensors, num_steps=fx.num_steps,
                                     noise=ref["noise"]))
                for n, m in models.items()}

    return jax.device_get(run(params)), ref


@pytest.mark.parametrize("name", ["forcevla", "forcevla2"])
def test_identity_at_init_on_openpi_fixture(name, fixture_outputs):
    """Zero-initialised output paths: a fresh baseline is pi0.5 (ForceVLA with `out_init="zeros"`)."""
    out, ref = fixture_outputs
    v, a = out[name]
    for row in (compare("v_t", v, ref["v_t"], TOLERANCE), compare("sample_actions", a, ref["sample_actions"], TOLERANCE)):
        assert row.passed, (name, row)


@pytest.fixture(scope="module")
def trained(vla, inputs, small_psr_vla):
    """Each baseline at init and after two AdamW steps on one batch: the three inits in one compiled program,
    the three baselines' two steps in another (they share pi0.5's kernels, which XLA compiles once per
    program; one step program per baseline compiled them three times).

    `model.init(key 0)` draws pi0.5's part as `pi05.init(split(key 0)[0])`, as PSR-VLA's init does: with the
    same pi0.5 config that is conftest's shared small PSR-VLA's, so its pi0.5 part is passed in (compiling
    pi0.5's init once per baseline costs more than a training step) and only the heads are drawn here."""
    shared_model, shared_params = small_psr_vla
    assert shared_model.config.pi05 == vla.pi05
    pi05_params = {k: shared_params[k] for k in partition.PI05_KEYS}
    obs, sensors, _, actions = inputs
    models = {name: get_method(name, vla, remat=False) for name in BASELINES}
    params = jax.jit(lambda key, p: {n: m.init(key, p) for n, m in models.items()})(jax.random.key(0), pi05_params)
    split = {name: partition.split(params[name], "stage2") for name in BASELINES}  # (trainable, frozen)
    tx = optax.adamw(1e-2)

    def step(name, trainable, opt):
        def loss_fn(t):
            per_step, metrics = stage2_loss_and_metrics(
                models[name], partition.merge(t, split[name][1]), jax.random.key(1), obs, sensors, actions,
                train=False)
            return jnp.mean(per_step), metrics

        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(trainable)
        updates, opt = tx.update(grads, opt, trainable)
        return optax.apply_updates(trainable, updates), opt, grads, metrics

    @jax.jit
    def two_steps(trainables):
        out = {}
        for name, t in trainables.items():
            t1, opt1, g1, m1 = step(name, t, tx.init(t))
            t2, _, g2, m2 = step(name, t1, opt1)
            out[name] = dict(after=t2, grads=(g1, g2), metrics=(m1, m2))
        return out

    runs = two_steps({name: split[name][0] for name in BASELINES})
    return {name: dict(model=models[name], params=params[name], frozen=split[name][1], **runs[name])
            for name in BASELINES}


@pytest.mark.parametrize("name", BASELINES)
def test_parameter_groups_before_and_after_a_step(name, trained):
    run = trained[name]
    params, after = run["params"], run["after"]
    assert set(partition.groups(params)) == {"pi05"} | NEW_KEYS[name]
    assert run["frozen"] == {}, "Stage 2 trains everything a baseline has"
    shapes = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype), t)  # noqa: E731
    assert shapes(after) == shapes(params)
    assert shapes(params) == shapes(run["model"].abstract_params())
    counts = run["model"].num_params()
    assert counts["total"] == sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    assert counts["pi05"] == sum(int(np.prod(x.shape)) for k in partition.PI05_KEYS for x in jax.tree.leaves(params[k]))


def _norm(tree) -> float:
    return float(np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64))) for x in jax.tree.leaves(tree))))


def test_stage2_gradients_reach_new_parameters(trained):
    g1, _ = trained["pi05"]["grads"]
    assert _norm(g1["PaliGemma"]) > 0 and _norm(g1["action_out_proj"]) > 0

    g1, _ = trained["forcevla"]["grads"]
    head = g1["forcevla"]
    for part in ("force_in_proj", "encoder_in_norm", "attention", "mlp_in", "out_proj"):
        assert _norm(head[part]) > 0, part
    assert _norm(head["moe"]["router_kernel"]) > 0  # raw top-1 gates: the router learns from the flow loss
    assert _norm(g1["PaliGemma"]["llm"]) > 0

    # ForceVLA2 starts at identity (zero down projections and bypass): step 1 moves those, and from step 2
    # on every one of its parameters gets a gradient, the router and the cross-modal interaction included.
    g1, g2 = trained["forcevla2"]["grads"]
    assert _norm(g1["forcevla2"]["cross_scale_moe"]["down"]) > 0 and _norm(g1["forcevla2"]["cross_scale_moe"]["bypass"]) > 0
    for path, leaf in jax.tree_util.tree_leaves_with_path(g2["forcevla2"]):
        assert np.any(np.asarray(leaf) != 0), jax.tree_util.keystr(path)


def test_router_diagnostics(trained):
    m = trained["forcevla"]["metrics"][0]
    assert m["forcevla/moe/expert_load"].shape == (4,)  # top-1 of ForceVLA's 4 experts
    np.testing.assert_allclose(float(jnp.sum(m["forcevla/moe/expert_load"])), 1.0, rtol=1e-6)
    assert 0.0 <= float(m["forcevla/moe/dropped_fraction"]) <= 1.0
    assert "route_loss" not in m  # ForceVLA never adds its auxiliary losses

    m = trained["forcevla2"]["metrics"][1]
    assert m["forcevla2/moe/expert_load"].shape == (3,)  # top-1 of three
    np.testing.assert_allclose(float(jnp.sum(m["forcevla2/moe/expert_load"])), 1.0, rtol=1e-6)
    assert float(m["forcevla2/moe/dropped_fraction"]) == 0.0  # no capacity limit
    assert float(m["route_loss"]) > 0
    assert set(trained["pi05"]["metrics"][0]) == {"flow_mse"}


def test_identity_vs_pi05(trained):
    """ForceVLA's own out_proj init (xavier) perturbs pi0.5 from the start; ForceVLA2 at init gives
    exactly plain pi0.5's loss (same pi0.5 weights, same rng)."""
    m_fv, m_pi = trained["forcevla"]["metrics"][0], trained["pi05"]["metrics"][0]
    m_fv2 = trained["forcevla2"]["metrics"][0]
    assert abs(float(m_fv["flow_mse"]) - float(m_pi["flow_mse"])) > 1e-3
    np.testing.assert_allclose(float(m_fv2["flow_mse"]), float(m_pi["flow_mse"]), rtol=1e-6)


@pytest.mark.parametrize("name, once", [("forcevla", "forcevla_head"), ("forcevla2", "forcevla2_context")])
def test_head_runs_once_per_sample_actions(name, once, trained, inputs):
    """The request-only part of the head is one call outside the flow loop, none inside it."""
    model, params = trained[name]["model"], trained[name]["params"]
    obs, sensors, *_ = inputs
    jaxpr = jax.make_jaxpr(lambda p: model.sample_actions(p, jax.random.key(0), obs, sensors, num_steps=5))(params).jaxpr
    assert _count_calls(jaxpr, once) == (1, 0)


def test_bad_inputs_raise_named_errors(trained, inputs, vla):
    obs, sensors, _, actions = inputs
    model, params = trained["forcevla"]["model"], trained["forcevla"]["params"]

    def replace(**kw):
        return SensorHistory(**{**{f: getattr(sensors, f) for f in sensors.__dataclass_fields__}, **kw})

    nan_ft = np.array(sensors.ft_history)
    nan_ft[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match="ft_history: expected float\\[B=2, h=6, C_ft=12\\], got float32\\[2, 6, 6\\]"):
        model.sample_actions(params, jax.random.key(0), obs, replace(ft_history=np.zeros((2, 6, 6), np.float32)))
    with pytest.raises(ValueError, match="ft_history: non-finite value nan at index \\(0, 1, 2\\)"):
        trained["forcevla2"]["model"].stage2_loss(trained["forcevla2"]["params"], jax.random.key(0), obs, replace(ft_history=nan_ft), actions)
    with pytest.raises(ValueError, match="actions: expected shape \\(B, 4, 8\\)"):
        model.stage2_loss(params, jax.random.key(0), obs, sensors, actions[:, :2])
    # pi0.5 reads no sensors at all: None is fine.
    pi05_model = trained["pi05"]["model"]
    a = jax.eval_shape(lambda p: pi05_model.sample_actions(p, jax.random.key(0), obs, None, num_steps=1), trained["pi05"]["params"])
    assert a.shape == actions.shape
    with pytest.raises(ValueError, match="forcevla2.top_k: the paper's Cross-Scale MoE is Top-1"):
        CrossScaleConfig(top_k=2)
    with pytest.raises(ValueError, match="forcevla2.scales: windows must be in \\[1, h=6\\]"):
        get_method("forcevla2", vla, scales=(1, 3, 12))
    with pytest.raises(ValueError, match="forcevla.top_k must be in \\[1, num_experts=4\\]"):
        get_method("forcevla", vla, top_k=5)
    with pytest.raises(ValueError, match="pi0.5's"):
        model.init(jax.random.key(0), {**params})


def _head_outputs(name, vla, prompt_tokens: int = 1):
    """(hook output as a function of the F/T history [B, S, E], prefix_out, prefix mask, sensors) of a
    method's head with random weights (its zero-initialized leaves too), on a prefix whose prompt holds
    `prompt_tokens` real tokens and padding after them, as the loader pads a short prompt."""
    from openpi_bridge.pi05 import Prefix

    model = get_method(name, vla)

    @jax.jit  # one compile (op by op, the head's init and the noise compile each op on its own) ...
    @batched_random  # ... with the noise draws of all leaves gathered (openpi_bridge.batched_random)
    def random_head(rng, noise_rng):
        head = model.init_head(rng)
        keys = iter(jax.random.split(noise_rng, len(jax.tree.leaves(head))))
        return jax.tree.map(lambda x: x + 0.1 * jax.random.normal(next(keys), x.shape, x.dtype), head)

    head = random_head(jax.random.key(3), jax.random.key(4))
    p = vla.pi05
    n_img = len(p.image_keys) * p.num_image_tokens
    n = n_img + p.max_token_len
    b = 2
    rng = np.random.default_rng(0)
    prefix_out = jnp.asarray(rng.standard_normal((b, n, p.paligemma.width)), jnp.float32)
    mask = jnp.broadcast_to(jnp.arange(n) < n_img + prompt_tokens, (b, n))
    prefix = Prefix(tokens=prefix_out, input_mask=mask, ar_mask=jnp.zeros((n,), bool),
                    image_tokens=jnp.zeros((b, len(p.image_keys), p.num_image_tokens, p.paligemma.width)),
                    image_masks=jnp.ones((b, len(p.image_keys)), bool))
    sensors = random_sensors(PSRVLA(vla, remat=False), b)
    suffix_out = jnp.asarray(rng.standard_normal((b, p.action_horizon, p.action_expert.width)), jnp.float32)

    def out(ft_history, prefix_out=prefix_out):
        s = dataclasses.replace(sensors, ft_history=ft_history)
        return model.output_hook_factory({name: head}, s, None)(prefix, prefix_out)(suffix_out)

    return out, prefix_out, mask, sensors


@pytest.mark.parametrize("name", ["forcevla", "forcevla2"])
def test_force_reaches_every_action_position(name, vla):
    """The F/T input reaches each of the k action tokens (a nonzero gradient on every one), with a 1-token
    prompt so that the last k head tokens of ForceVLA are prompt padding and the force token. ForceVLA's
    fusion attention masks padded *keys* only, as its authors' unmasked attention never lets padding in:
    a padded token's value reaches no other row."""
    out, prefix_out, mask, sensors = _head_outputs(name, vla)
    k = vla.pi05.action_horizon
    # One compiled program (op-by-op, the Jacobian's many small ops each compile on their own).
    jac = jax.jit(jax.jacobian(lambda ft: out(ft)[0]))(jnp.asarray(sensors.ft_history))  # [k, E, B, h, C]
    per_position = np.sqrt(np.sum(np.square(np.asarray(jac)), axis=(1, 2, 3, 4)))
    assert per_position.shape == (k,)
    assert np.all(per_position > 1e-2 * per_position.max()), per_position
    if name == "forcevla":
        from psr_jax.methods.forcevla import ForceVLA

        model = get_method(name, vla)
        assert isinstance(model, ForceVLA)
        padded = np.flatnonzero(~np.asarray(mask[0]))
        assert len(padded) >= k  # every one of the last k rows but the force token's is padding
        # Changing one padded prefix token changes no other row of the head's output (keys masked).
        head = jax.jit(model.init_head)(jax.random.key(3))
        ft_now = jnp.asarray(sensors.ft_history[:, -1])
        apply = jax.jit(lambda h, x: model.head.apply({"params": h}, x, mask, ft_now)[0])  # one program, both inputs
        y1, y2 = apply(head, prefix_out), apply(head, prefix_out.at[:, padded[0]].add(10.0))
        change = np.abs(np.asarray(y2 - y1)).max(axis=(0, 2))
        assert change[padded[0]] > 0 and np.all(np.delete(change, padded[0]) == 0), change
