"""PSR-VLA (issue 4): identity at init on the openpi fixture, gradient isolation, alignment wiring,
Z computed once per `sample_actions`, and named errors for bad observations."""

from __future__ import annotations

import json

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import FIXTURES
from psr_eval.programs import cli

from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig
from openpi_bridge.observation import Observation
from psr_jax import partition
from psr_jax.injection import ALIGNMENTS
from psr_jax.psr_vla import PSRVLA, SensorHistory, tiny_config_for
from psr_jax.vla_parity import perturb_injection, random_sensors

B = 2
# The depth of the small model most tests here share (conftest's small_psr_vla, test_train_flag.py,
# test_methods.py): 3 expert layers give the encoder one layer of each kind (modality-independent, fusion,
# refinement: levels_for_expert_depth) and three injection sites, which is all that gradient isolation,
# the train flag or scanned-vs-segmented injection need; half the layers of 6 to compile (the encoder and a
# segmented expert are unrolled per level). The alignment test keeps the paper's 6 levels.
SHARED_DEPTH = 3


def small_pi05(depth: int = 6) -> Pi05Config:
    """A pi0.5 small enough to differentiate in seconds: 28 px images (4 tokens per camera)."""
    gemma = GemmaConfig(width=32, depth=depth, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8)
    return Pi05Config(
        paligemma=gemma,
        action_expert=GemmaConfig(width=16, depth=depth, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=8),
        siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=(14, 14)),
        action_dim=8,
        action_horizon=4,
        max_token_len=6,
        vocab_size=64,
        dtype="float32",
        image_resolution=(28, 28),
    )


def make_model(alignment: str = "default", depth: int = 6) -> PSRVLA:
    return PSRVLA(tiny_config_for(small_pi05(depth), alignment=alignment), remat=False)


def make_inputs(model: PSRVLA, seed: int = 0):
    c = model.config.pi05
    rng = np.random.default_rng(seed)
    obs = Observation(
        images={k: rng.uniform(-1, 1, (B, 28, 28, 3)).astype(np.float32) for k in c.image_keys},
        image_masks={k: np.array([True, k != "left_wrist_0_rgb"]) for k in c.image_keys},
        state=rng.standard_normal((B, c.action_dim)).astype(np.float32),
        tokenized_prompt=rng.integers(0, c.vocab_size, (B, c.max_token_len)).astype(np.int32),
        tokenized_prompt_mask=np.array([[True] * 6, [True] * 3 + [False] * 3]),
    )
    sensors = random_sensors(model, B, seed)
    p = model.config.psr
    targets = {
        "future_ft": rng.standard_normal((B, p.horizon, p.ft_channels)).astype(np.float32),
        "future_effort": rng.standard_normal((B, p.horizon, p.effort_channels)).astype(np.float32),
        "future_mask": np.ones((B, p.horizon), bool),
        "displacement": rng.standard_normal((B, p.action_dim)).astype(np.float32),
        "displacement_mask": np.ones((B, p.action_dim), bool),
    }
    actions = rng.standard_normal((B, c.action_horizon, c.action_dim)).astype(np.float32)
    return obs, sensors, targets, actions


@pytest.fixture(scope="module")
def small(small_psr_vla):
    model, params = small_psr_vla  # make_model() at init from key 0 (conftest's, shared with test_train_flag.py)
    return model, params, *make_inputs(model)


def test_identity_at_init_on_openpi_fixture(tmp_path, capsys):
    """`psr parity FIXTURE --model psr_vla`: identity to 1e-5 relative, then perturbed injections move it."""
    out = tmp_path / "parity.json"
    rc = cli.main(["parity", str(FIXTURES / "openpi_pi05_tiny_a"), "--model", "psr_vla", "--json", str(out)])
    table = capsys.readouterr().out
    assert rc == 0, table
    report = json.loads(out.read_text())
    assert set(report["outputs"]) == {"v_t", "sample_actions", "sample_actions_num_steps_1"}
    assert report["passed"] is True and report["worst_rel"] <= 1e-5
    assert all(r["changed"] and r["max_rel"] >= 1e-3 for r in report["perturbed"].values())


def test_parameter_partition(small):
    model, params, *_ = small
    assert set(partition.groups(params)) == {"pi05", "psr_encoder", "psr_injection", "psr_decoder"}
    t1, f1 = partition.split(params, "stage1")
    assert set(t1) == {"psr_encoder", "psr_decoder"}
    assert set(f1) == set(partition.PI05_KEYS) | {"psr_injection"}
    t2, f2 = partition.split(params, "stage2")
    assert set(f2) == {"psr_decoder"}
    assert partition.merge(t2, f2) == params
    with pytest.raises(KeyError, match="belongs to no PSR-VLA part"):
        partition.group_of("mystery")


def test_stage1_gradients_never_reach_pi05(small, stage2):
    model, params, *_ = small
    trainable, frozen = partition.split(params, "stage1")
    used = partition.frozen_used(frozen, "stage1")  # SigLIP only: what Stage 1 reads
    assert set(used) == {"PaliGemma"} and set(used["PaliGemma"]) == {"img"}
    grads, split_grads, (narrow_loss, narrow_grads), loss = stage2[1]["stage1"]  # stage2's program
    assert float(narrow_loss) == float(loss)
    for a, b in zip(jax.tree.leaves(split_grads), jax.tree.leaves(narrow_grads), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert partition.frozen_used(partition.split(params, "stage2")[1], "stage2") == {}
    for key in partition.PI05_KEYS:
        for leaf in jax.tree.leaves(grads[key]):
            assert not np.any(np.asarray(leaf)), f"pi0.5 leaf under {key} got a Stage-1 gradient"
    assert _norm(grads["psr_encoder"]) > 0
    assert _norm(grads["psr_decoder"]) > 0

    # The training split differentiates only the trainable part and plans no optimizer state for pi0.5.
    assert set(split_grads) == {"psr_encoder", "psr_decoder"}
    opt_state = jax.eval_shape(optax.adamw(1e-4).init, trainable)  # its tree (nothing to compile)
    state_keys = {k for path, _ in jax.tree_util.tree_leaves_with_path(opt_state) for k in _dict_keys(path)}
    assert not state_keys & set(partition.PI05_KEYS)
    assert "psr_encoder" in state_keys


def _dict_keys(path):
    return [p.key for p in path if isinstance(p, jax.tree_util.DictKey)]


def _norm(tree) -> float:
    """The global L2 norm of a tree, in numpy (eager jnp would compile once per leaf shape)."""
    return float(np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64))) for x in jax.tree.leaves(tree))))


STAGE2_KEY = jax.random.key(3)
SAMPLE_STEPS = 5


def _segmented_factory(model, sensors):
    """PSR-VLA's hook factory with each ScannedHook turned into a plain hook, so that the mixture splits its
    scan at every injection site (the layout before the scanned injection)."""
    from openpi_bridge.gemma import ScannedHook

    def split_factory(p):
        scanned = model.hook_factory(p, sensors)

        def factory(prefix):
            hook = scanned(prefix)
            assert isinstance(hook, ScannedHook)
            return lambda j, h: hook.fn(j, h)

        return factory

    return split_factory


@pytest.fixture(scope="module")
def stage2(small):
    """One compiled program for every quantity the tests below compare (XLA compiles a program's distinct
    kernels once, and these all run the same small model: one program compiles in a fraction of the time
    of one per test). At init (zero injection output projections): PSR-VLA's Stage-2 loss, pi0.5's own loss
    on the same key, the diagnostics variant, and the Stage-1 gradients three ways (all parameters, the
    training split, the split with only the frozen leaves Stage 1 reads). With the injections perturbed
    (non-zero, so that gradients reach the encoder through them): the mean Stage-2 loss and its gradient
    and actions sampled with Z cached (the default) and recomputed, and the same loss, gradient and
    sampling with the expert's scan split at every injection site."""
    model, params, obs, sensors, targets, actions = small
    bumped = perturb_injection(params)
    trainable, frozen = partition.split(params, "stage1")
    used = partition.frozen_used(frozen, "stage1")
    segmented = _segmented_factory(model, sensors)

    @jax.jit
    def run(params, bumped, pi05_only, trainable, frozen, used):
        loss = lambda p: jnp.mean(model.stage2_loss(p, STAGE2_KEY, obs, sensors, actions))  # noqa: E731
        value, grads = jax.value_and_grad(loss)(bumped)
        s1 = lambda p: model.stage1_loss(p, obs, sensors, targets)[0]  # noqa: E731
        split_loss = lambda p: jnp.mean(model.pi05.compute_loss(  # noqa: E731
            p, STAGE2_KEY, obs, actions, hook_factory=segmented(p), hook_layers=model.sites.layers))
        sample = lambda p, **kw: model.sample_actions(p, jax.random.key(0), obs, sensors,  # noqa: E731
                                                      num_steps=SAMPLE_STEPS, **kw)
        return dict(
            ours=model.stage2_loss(params, STAGE2_KEY, obs, sensors, actions),
            base=model.pi05.compute_loss(pi05_only, STAGE2_KEY, obs, actions),
            with_metrics=model.stage2_loss_and_metrics(params, STAGE2_KEY, obs, sensors, actions),
            bumped_loss=value,
            bumped_grads=grads,
            bumped_sample=sample(bumped),
            bumped_sample_uncached=sample(bumped, cache_z=False),
            segmented=jax.value_and_grad(split_loss)(bumped),
            segmented_sample=model.pi05.sample_actions(bumped, jax.random.key(0), obs, num_steps=SAMPLE_STEPS,
                                                       hook_factory=segmented(bumped),
                                                       hook_layers=model.sites.layers),
            stage1=(jax.grad(s1)(params), jax.grad(lambda t: s1(partition.merge(t, frozen)))(trainable),
                    jax.value_and_grad(lambda t: s1(partition.merge(t, used)))(trainable), s1(params)),
        )

    return bumped, run(params, bumped, {k: params[k] for k in partition.PI05_KEYS}, trainable, frozen, used)


def test_stage2_trains_all_but_decoder(stage2):
    _, out = stage2
    grads, ours, base, (loss_m, metrics) = out["bumped_grads"], out["ours"], out["base"], out["with_metrics"]
    # The diagnostics variant: the same loss bit for bit, plus the encoder MoE's routing metrics as Stage 1
    # reports them (expert loads of every MoE layer and stream, dropped fractions).
    np.testing.assert_array_equal(np.asarray(loss_m), np.asarray(ours))
    loads = {k: np.asarray(v) for k, v in metrics.items() if k.endswith("/expert_load")}
    assert loads and all(k.startswith("moe/") for k in loads) and "route_loss" not in metrics
    assert {k.replace("/expert_load", "/dropped_fraction") for k in loads} <= set(metrics)
    assert float(metrics["flow_mse"]) == pytest.approx(float(np.mean(ours)))
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(grads["psr_decoder"]))
    for key in ("psr_encoder", "psr_injection", "PaliGemma", "action_in_proj"):
        assert _norm(grads[key]) > 0, key
    # At init (zero output projections) Stage 2 equals pi0.5's own loss.
    np.testing.assert_allclose(np.asarray(ours), np.asarray(base), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("alignment", ALIGNMENTS)
def test_alignment_wires_levels_to_sites(alignment):
    # The paper's 6 levels and 6 expert layers (the tables below). Only the injection's parameters are read:
    # PSR-VLA's init(key 0) of them, compiled alone (the rest of the init is dead code, dropped before XLA).
    model = make_model(alignment, depth=6)
    injection = jax.jit(lambda k: model.init_psr(k)["psr_injection"])(jax.random.split(jax.random.key(0))[1])
    params = perturb_injection({"psr_injection": injection})
    n_sites = len(model.sites.layers)
    h = jax.random.normal(jax.random.key(5), (B, model.config.pi05.action_horizon, model.config.pi05.action_expert.width))
    z = jax.random.normal(jax.random.key(6), (model.config.psr.num_layers, B, model.config.psr.num_tokens, model.config.psr.width))
    z_mask = jnp.ones(z.shape[1:3], bool)

    @jax.jit
    def site_outputs(z):
        cache = model.injection.apply({"params": params["psr_injection"]}, z, z_mask, method="precompute")
        hook = model.hook_from_cache(params, cache)
        return jnp.stack([hook(j, h) for j in range(n_sites)])

    base = site_outputs(z)
    wiring = []
    for level in range(z.shape[0]):
        changed = jnp.abs(site_outputs(z.at[level].add(1.0)) - base).max(axis=(1, 2, 3)) > 0
        wiring.append([j for j in range(n_sites) if bool(changed[j])])
    expected = {
        "default": [[0], [1], [2], [3], [4], [5]],
        "reversed": [[5], [4], [3], [2], [1], [0]],
        "shared_z6": [[], [], [], [], [], [0, 1, 2, 3, 4, 5]],
        "output_level": [[0]] * 6,
    }[alignment]
    assert wiring == expected
    expected_layers = (5,) if alignment == "output_level" else (0, 1, 2, 3, 4, 5)
    assert model.sites.layers == expected_layers


def _count_calls(jaxpr, name, inside_loop=False):
    """(calls outside any while loop, calls inside one) of nested jit `name` in a closed jaxpr."""
    outside = inside = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("pjit", "jit") and eqn.params.get("name") == name:
            if inside_loop:
                inside += 1
            else:
                outside += 1
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            o, i = _count_calls(sub, name, inside_loop or eqn.primitive.name == "while")
            outside, inside = outside + o, inside + i
    return outside, inside


@pytest.mark.parametrize("cache_z", [True, False])
def test_encoder_runs_once_per_sample_actions(cache_z, small, stage2):
    model, params, obs, sensors, *_ = small

    def sample(p):
        return model.sample_actions(p, jax.random.key(0), obs, sensors, num_steps=SAMPLE_STEPS, cache_z=cache_z)

    jaxpr = jax.make_jaxpr(sample)(params).jaxpr
    outside, inside = _count_calls(jaxpr, "psr_encoder")
    assert (outside, inside) == ((1, 0) if cache_z else (0, 1))
    if cache_z:
        # Caching changes where Z is computed, not what is computed (the cached sample: stage2's program).
        _, out = stage2
        np.testing.assert_allclose(np.asarray(out["bumped_sample"]), np.asarray(out["bumped_sample_uncached"]),
                                   rtol=1e-5, atol=1e-5)


def test_bad_observations_raise_named_errors(small):
    model, params, obs, sensors, targets, actions = small

    def replace(**kw):
        return SensorHistory(**{**{f: getattr(sensors, f) for f in sensors.__dataclass_fields__}, **kw})

    nan_effort = np.array(sensors.joint_effort_history)
    nan_effort[1, 2, 3] = np.nan
    cases = {
        "ft_history: expected float\\[B=2, h=6, C_ft=12\\], got float32\\[2, 6, 6\\]": replace(
            ft_history=np.zeros((B, 6, 6), np.float32)
        ),
        "joint_effort_history: non-finite value nan at index \\(1, 2, 3\\)": replace(joint_effort_history=nan_effort),
        "history_mask: expected bool": replace(history_mask=np.ones((B, 6), np.float32)),
        "ft_history: non-finite value inf": replace(ft_history=np.full((B, 6, 12), np.inf, np.float32)),
    }
    for pattern, bad in cases.items():
        with pytest.raises(ValueError, match=pattern):
            model.sample_actions(params, jax.random.key(0), obs, bad)
    no_cam = Observation(
        images={k: v for k, v in obs.images.items() if k != "base_0_rgb"},
        image_masks=obs.image_masks,
        state=obs.state,
        tokenized_prompt=obs.tokenized_prompt,
        tokenized_prompt_mask=obs.tokenized_prompt_mask,
    )
    with pytest.raises(ValueError, match="missing cameras \\['base_0_rgb'\\]"):
        model.stage2_loss(params, jax.random.key(0), no_cam, sensors, actions)
    with pytest.raises(ValueError, match="future_mask"):
        model.stage1_loss(params, obs, sensors, {k: v for k, v in targets.items() if k != "future_mask"})



def test_scanned_injection_equals_the_segmented_one(stage2):
    """PSR-VLA's hook is a ScannedHook: the action expert stays one scan with Eq. (3) in its body. It must
    compute what the same hook computes between scan segments (the layout before), in the training loss,
    its gradient and in sampling, with the injections perturbed so that they matter (both sides: stage2's
    program)."""
    _, out = stage2
    l_split, g_split = out["segmented"]
    l_scan, g_scan = out["bumped_loss"], out["bumped_grads"]
    np.testing.assert_allclose(float(l_scan), float(l_split), rtol=1e-6)
    assert _norm(g_scan["psr_injection"]) > 0
    for a, b in zip(jax.tree.leaves(g_scan), jax.tree.leaves(g_split), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(out["bumped_sample"]), np.asarray(out["segmented_sample"]), rtol=1e-5,
                               atol=1e-6)
