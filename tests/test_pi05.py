"""pi0.5 model graph: configs, observation checks, masks, the action-expert hook, GQA/MHA, bf16.

Output parity with openpi is `test_parity.py`; this file checks the structure around it. Jitted
functions are shared through module-scoped fixtures to keep compile time down.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpi_bridge.checkpoint import flatten_params, load_params
from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig, gemma_variant, pi05_preset
from openpi_bridge.gemma import GemmaMixture, ScannedHook, rms_norm
from openpi_bridge.observation import Observation, preprocess_observation, validate_observation
from openpi_bridge.pi05 import Pi05, make_attn_mask

FIXTURE = pathlib.Path(__file__).resolve().parent / "fixtures" / "openpi_pi05_tiny_a"


# --------------------------------------------------------------------------------------------------
# Shared state


@pytest.fixture(scope="module")
def fx():
    meta = json.loads((FIXTURE / "meta.json").read_text())
    config = Pi05Config.from_fixture_meta(meta)
    model = Pi05(config)
    params = load_params(FIXTURE / "params", model.abstract_params(), dtype=jnp.float32)
    with np.load(FIXTURE / "reference.npz") as npz:
        ref = {k: npz[k] for k in npz.files}
    obs = Observation(
        images={c: ref[f"obs/images/{c}"] for c in config.image_keys},
        image_masks={c: ref[f"obs/image_masks/{c}"] for c in config.image_keys},
        state=ref["obs/state"],
        tokenized_prompt=ref["obs/tokenized_prompt"],
        tokenized_prompt_mask=ref["obs/tokenized_prompt_mask"],
    )
    return {"meta": meta, "config": config, "model": model, "params": params, "ref": ref, "obs": obs}


@pytest.fixture(scope="module")
def velocity_fn(fx):
    return jax.jit(fx["model"].velocity)


def _small_mixture(num_kv_heads: int = 1, depth: int = 6) -> GemmaMixture:
    pg = GemmaConfig(width=32, depth=depth, mlp_dim=48, num_heads=4, num_kv_heads=num_kv_heads, head_dim=8)
    ae = GemmaConfig(width=16, depth=depth, mlp_dim=24, num_heads=4, num_kv_heads=num_kv_heads, head_dim=8)
    return GemmaMixture(configs=(pg, ae), adarms_cond_dims=(None, 16), vocab_size=64)


def _random_params(abstract, seed: int, scale: float = 0.2):
    """N(0, scale²) in every leaf of an abstract tree, drawn by numpy (no init to compile).

    Unlike a fresh init, norms and the adaRMS modulation are non-zero, so every layer matters.
    """
    rng = np.random.RandomState(seed)
    return jax.tree.map(lambda a: (scale * rng.standard_normal(a.shape)).astype(a.dtype), abstract)


@pytest.fixture(scope="module")
def mixture_case():
    """A small mixture, its parameters and a joint prefix+suffix input (6 prefix, 4 suffix tokens)."""
    mix = _small_mixture()
    params = _random_params(jax.eval_shape(mix.init, jax.random.key(0)), seed=1)
    k1, k2, k3 = jax.random.split(jax.random.key(3), 3)
    b, p, s = 2, 6, 4
    prefix = jax.random.normal(k1, (b, p, 32))
    suffix = jax.random.normal(k2, (b, s, 16))
    cond = jax.random.normal(k3, (b, 16))
    input_mask = jnp.array([[True] * (p + s), [True] * (p - 2) + [False] * 2 + [True] * s])
    ar = jnp.array([False] * p + [True] + [False] * (s - 1))
    mask = make_attn_mask(input_mask, ar)
    positions = jnp.cumsum(input_mask, axis=1) - 1
    return {"mix": mix, "params": params, "prefix": prefix, "suffix": suffix, "cond": cond, "mask": mask,
            "positions": positions, "input_mask": input_mask, "p": p}


# --------------------------------------------------------------------------------------------------
# Configs


def test_fixture_config_read_from_meta(fx):
    cfg, meta = fx["config"], fx["meta"]["config"]
    assert dataclasses.asdict(cfg.paligemma) == meta["paligemma"]
    assert dataclasses.asdict(cfg.action_expert) == meta["action_expert"]
    assert cfg.siglip.width == meta["siglip_decode_variant_override"]["width"]
    assert cfg.siglip.patch_size == tuple(meta["siglip_decode_variant_override"]["patch_size"])
    assert cfg.vocab_size == meta["vocab_size"]
    assert cfg.action_horizon == meta["pi0_config"]["action_horizon"]
    assert cfg.image_keys == tuple(fx["meta"]["image_key_order"])
    assert cfg.num_image_tokens == meta["num_image_tokens_per_camera"]
    assert cfg.prefix_len == fx["meta"]["prefix_len"]


def test_variants_and_presets():
    so400m = SiglipConfig.from_variant("So400m/14")
    assert (so400m.width, so400m.depth, so400m.mlp_dim, so400m.num_heads, so400m.patch_size) == (1152, 27, 4304, 16, (14, 14))
    b16 = SiglipConfig.from_variant("B/16", depth=2)
    assert (b16.width, b16.depth, b16.patch_size) == (768, 2, (16, 16))
    assert gemma_variant("gemma_2b").mlp_dim == 16_384 and gemma_variant("gemma_300m").width == 1024
    base = pi05_preset("pi05_base")
    assert (base.action_dim, base.action_horizon, base.max_token_len, base.vocab_size) == (32, 50, 200, 257_152)
    with pytest.raises(ValueError, match="Did you mean 'pi05_base'"):
        pi05_preset("pi05_bsae")
    with pytest.raises(ValueError, match="Did you mean 'gemma_2b'"):
        gemma_variant("gemma_2bb")
    with pytest.raises(ValueError, match="So400m"):
        SiglipConfig.from_variant("So400/14")
    with pytest.raises(ValueError, match="num_heads"):
        GemmaConfig(width=8, depth=1, mlp_dim=8, num_heads=3, num_kv_heads=2, head_dim=4)
    with pytest.raises(ValueError, match="head_dim"):
        Pi05Config(action_expert=dataclasses.replace(gemma_variant("gemma_300m"), head_dim=128))


# --------------------------------------------------------------------------------------------------
# Observation boundary


def test_observation_validation_names_the_field(fx):
    cfg, obs = fx["config"], fx["obs"]
    validate_observation(obs, cfg)
    images = {k: v for k, v in obs.images.items() if k != "right_wrist_0_rgb"}
    with pytest.raises(ValueError, match=r"missing cameras \['right_wrist_0_rgb'\]"):
        validate_observation(dataclasses.replace(obs, images=images), cfg)
    with pytest.raises(ValueError, match=r"state: expected shape \(2, 32\).*got shape \(2, 7\)"):
        validate_observation(dataclasses.replace(obs, state=obs.state[:, :7]), cfg)
    with pytest.raises(ValueError, match=r"tokenized_prompt: expected shape \(2, 48\) \(int\), got shape \(2, 48\) dtype float32"):
        validate_observation(dataclasses.replace(obs, tokenized_prompt=obs.tokenized_prompt.astype(np.float32)), cfg)
    bad_mask = dict(obs.image_masks, base_0_rgb=np.ones((2,), np.int32))
    with pytest.raises(ValueError, match=r"image_masks\['base_0_rgb'\]: expected shape \(2,\) \(bool\)"):
        validate_observation(dataclasses.replace(obs, image_masks=bad_mask), cfg)
    uint8 = dict(obs.images, base_0_rgb=np.zeros((2, 224, 224, 3), np.uint8))
    with pytest.raises(ValueError, match="from_dict"):
        validate_observation(dataclasses.replace(obs, images=uint8), cfg)
    with pytest.raises(ValueError, match=r"x_t: expected shape \(B, 10, 32\)"):
        fx["model"].velocity(fx["params"], obs, jnp.zeros((2, 9, 32)), jnp.ones((2,)))


def test_from_dict_and_preprocessing(fx):
    cfg = fx["config"]
    raw = np.full((1, 112, 224, 3), 255, np.uint8)  # half height: resized with padding
    obs = Observation.from_dict(
        {"image": {k: raw for k in cfg.image_keys}, "image_mask": {}, "state": np.zeros((1, 32), np.float32)}
    )
    np.testing.assert_allclose(obs.images["base_0_rgb"], 1.0)
    out = preprocess_observation(obs, cfg)
    image = np.asarray(out.images["base_0_rgb"])
    assert image.shape == (1, 224, 224, 3)
    np.testing.assert_allclose(image[0, :56], -1.0)  # black padding above and below
    np.testing.assert_allclose(image[0, 56:168], 1.0)
    assert all(bool(m.all()) for m in out.image_masks.values())  # missing masks default to valid


# --------------------------------------------------------------------------------------------------
# Masks and what reaches the velocity


def test_masked_inputs_do_not_reach_the_velocity(fx, velocity_fn):
    obs, ref, params = fx["obs"], fx["ref"], fx["params"]
    base = np.asarray(velocity_fn(params, obs, ref["x_t"], ref["time"]))
    np.testing.assert_allclose(base, ref["v_t"], rtol=0, atol=1e-5 * np.abs(ref["v_t"]).max())
    # Item 1's left wrist camera is masked: changing it changes nothing; item 0's is valid and matters.
    images = dict(obs.images)
    images["left_wrist_0_rgb"] = -images["left_wrist_0_rgb"]
    v = np.asarray(velocity_fn(params, dataclasses.replace(obs, images=images), ref["x_t"], ref["time"]))
    assert np.array_equal(v[1], base[1])
    assert np.abs(v[0] - base[0]).max() > 1e-3  # item 0's camera is valid
    # Padded prompt ids and (in pi0.5) the continuous state never reach the model.
    prompt = np.where(obs.tokenized_prompt_mask, obs.tokenized_prompt, 7).astype(np.int32)
    v = np.asarray(velocity_fn(params, dataclasses.replace(obs, tokenized_prompt=prompt), ref["x_t"], ref["time"]))
    assert np.array_equal(v, base)
    v = np.asarray(velocity_fn(params, dataclasses.replace(obs, state=obs.state + 1.0), ref["x_t"], ref["time"]))
    assert np.array_equal(v, base)


def test_prefix_exposes_image_tokens_per_camera(fx):
    model, cfg = fx["model"], fx["config"]
    prefix = jax.jit(lambda p, o: model.embed_prefix(p, preprocess_observation(o, cfg)))(fx["params"], fx["obs"])
    b, c, n, w = prefix.image_tokens.shape
    assert (b, c, n, w) == (2, 3, cfg.num_image_tokens, cfg.paligemma.width)
    assert np.array_equal(np.asarray(prefix.tokens[:, : c * n]), np.asarray(prefix.image_tokens).reshape(b, c * n, w))
    assert np.array_equal(np.asarray(prefix.image_masks), np.array([[1, 1, 1], [1, 0, 1]], bool))


# --------------------------------------------------------------------------------------------------
# The action-expert hook


def _unrolled(case, sites, deltas):
    """Reference: the layer loop written out in Python, the hook's change applied after `sites`."""
    mix, params = case["mix"], case["params"]
    xs = (case["prefix"], case["suffix"])
    conds = (None, case["cond"])
    seen = []
    for layer in range(mix.depth):
        lp = jax.tree.map(lambda a, layer=layer: a[layer], params["layers"])
        xs, _ = mix._layer(lp, xs, None, case["positions"], case["mask"], conds)
        if layer in sites:
            seen.append(xs[1])
            xs = (xs[0], xs[1] + deltas[sites.index(layer)])
    return xs, seen


def test_hook_runs_after_the_chosen_layers(mixture_case):
    case = mixture_case
    mix, sites = case["mix"], (1, 3, 5)
    deltas = [0.1 * (j + 1) * jnp.ones((16,)) for j in range(len(sites))]

    @jax.jit
    def hooked(params, prefix, suffix):
        seen = []

        def hook(j, h):
            seen.append(h)
            return h + deltas[j]

        outs, _ = mix(params, [prefix, suffix], case["positions"], case["mask"], [None, case["cond"]],
                      expert_hook=hook, hook_layers=sites)
        return outs, seen

    (prefix_out, suffix_out), seen = hooked(case["params"], case["prefix"], case["suffix"])
    (_, ref_suffix), ref_seen = jax.jit(lambda: _unrolled(case, sites, deltas))()
    assert len(seen) == 3
    for a, b in zip(seen, ref_seen, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    # After the last layer comes the expert's (adaptive) final norm.
    ref_out = jax.jit(lambda x: rms_norm(case["params"]["final_norm_1"], x, case["cond"])[0])(ref_suffix)
    np.testing.assert_allclose(suffix_out, ref_out, rtol=1e-5, atol=1e-5)
    # The hook only touches the action expert: valid prefix tokens cannot see the suffix. (A padded
    # token's query row is fully masked, so its softmax is uniform over all keys: garbage, as in openpi.)
    unhooked, _ = jax.jit(lambda p: mix(p, [case["prefix"], case["suffix"]], case["positions"], case["mask"],
                                        [None, case["cond"]]))(case["params"])
    valid = np.asarray(case["input_mask"][:, : case["p"]])
    np.testing.assert_allclose(np.asarray(prefix_out)[valid], np.asarray(unhooked[0])[valid], rtol=1e-6, atol=1e-6)
    assert np.abs(np.asarray(suffix_out) - np.asarray(unhooked[1])).max() > 1e-2


def test_hook_does_not_unroll_or_duplicate_layers(mixture_case):
    """Contract 3: the hooked forward is a few `scan`s over slices of the stacked weights, one layer per body."""
    case = mixture_case
    mix = case["mix"]

    def forward(params, hook_layers):
        hook = (lambda j, h: h * 1.0) if hook_layers else None
        outs, _ = mix(params, [case["prefix"], case["suffix"]], case["positions"], case["mask"], [None, case["cond"]],
                      expert_hook=hook, hook_layers=hook_layers)
        return outs

    def scans(hook_layers):
        jaxpr = jax.make_jaxpr(lambda p: forward(p, hook_layers))(case["params"]).jaxpr
        out = []
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "scan":
                out.append((eqn.params["length"], _count_dots(eqn.params["jaxpr"].jaxpr)))
        top_dots = _count_dots(jaxpr, recurse=False)
        return out, top_dots

    plain, plain_top = scans(())
    hooked, hooked_top = scans((1, 3, 5))
    assert plain == [(6, plain[0][1])]
    assert [length for length, _ in hooked] == [2, 2, 2]  # layers [0,1], [2,3], [4,5]
    assert all(dots == plain[0][1] for _, dots in hooked)  # each body is exactly one layer
    assert hooked_top == plain_top  # nothing of a layer was pulled out of the loop
    # The parameter tree the forward consumes is the stacked one, unchanged.
    assert case["params"]["layers"]["attn"]["q_einsum"]["w"].shape[0] == mix.depth



@pytest.mark.parametrize("sites", [(1, 3, 5), (0, 1, 2, 3, 4, 5)])
def test_scanned_hook_is_one_scan_and_equals_the_split_one(mixture_case, sites):
    """A ScannedHook (traced site index) keeps the whole depth one scan, the hook inside its body (under a
    lax.cond where some layers have no site), and computes what the same hook computes between segments."""
    case = mixture_case
    mix = case["mix"]
    deltas = 0.1 * jnp.arange(1, len(sites) + 1, dtype=jnp.float32)[:, None] * jnp.ones((len(sites), 16))

    def hook(j, h):
        return h * 1.1 + deltas[j]

    def forward(params, scanned):
        outs, kv = mix(params, [case["prefix"], case["suffix"]], case["positions"], case["mask"], [None, case["cond"]],
                       expert_hook=ScannedHook(hook) if scanned else hook, hook_layers=sites)
        return outs, kv

    (p1, s1), kv1 = jax.jit(lambda p: forward(p, True))(case["params"])
    (p2, s2), kv2 = jax.jit(lambda p: forward(p, False))(case["params"])
    # The same float32 operations in another XLA program (one scan instead of segments): equal up to
    # reassociation, at the tolerance of the hook's reference test above.
    for a, b in ((p1, p2), (s1, s2), (kv1[0], kv2[0]), (kv1[1], kv2[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    jaxpr = jax.make_jaxpr(lambda p: forward(p, True))(case["params"]).jaxpr
    scans = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
    plain = jax.make_jaxpr(lambda p: mix(p, [case["prefix"], case["suffix"]], case["positions"], case["mask"],
                                         [None, case["cond"]]))(case["params"]).jaxpr
    plain_scan = next(e for e in plain.eqns if e.primitive.name == "scan")
    assert [e.params["length"] for e in scans] == [mix.depth]
    assert _count_dots(scans[0].params["jaxpr"].jaxpr) == _count_dots(plain_scan.params["jaxpr"].jaxpr)
    assert _count_dots(scans[0].params["jaxpr"].jaxpr, primitive="cond") == (0 if len(sites) == mix.depth else 1)

def _count_dots(jaxpr, recurse=True, primitive="dot_general"):
    n = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == primitive:
            n += 1
        if recurse:
            for sub in eqn.params.values():
                for item in sub if isinstance(sub, tuple) else (sub,):  # cond: a tuple of branch jaxprs
                    inner = item if hasattr(item, "eqns") else getattr(item, "jaxpr", None)  # remat: a bare Jaxpr
                    if inner is not None:
                        n += _count_dots(inner if hasattr(inner, "eqns") else inner.jaxpr, primitive=primitive)
    return n


def test_hook_consistent_across_joint_and_cached_paths(fx):
    """The same hook gives the same velocity in the joint pass and in the KV-cached suffix pass."""
    model, cfg, params, ref = fx["model"], fx["config"], fx["params"], fx["ref"]
    w = cfg.action_expert.width
    shift = 0.05 * jnp.sin(jnp.arange(w, dtype=jnp.float32))

    def hook(j, h):
        return h + (j + 1) * shift

    @jax.jit
    def both(params, obs, x_t, time):
        prefix = model.embed_prefix(params, preprocess_observation(obs, cfg))
        joint = model.joint_forward(params, prefix, x_t, time, expert_hook=hook, hook_layers=(0, 5))
        kv = model.prefix_kv_cache(params, prefix)
        cached = model.velocity_cached(params, prefix.input_mask, kv, x_t, time, expert_hook=hook, hook_layers=(0, 5))
        plain = model.velocity_cached(params, prefix.input_mask, kv, x_t, time)
        return joint.v_t, cached, plain

    joint, cached, plain = both(params, fx["obs"], ref["x_t"], ref["time"])
    scale = np.abs(ref["v_t"]).max()
    np.testing.assert_allclose(cached, joint, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(plain, ref["v_t"], rtol=0, atol=1e-5 * scale)
    assert np.abs(np.asarray(joint) - ref["v_t"]).max() > 1e-2


def test_hook_factory_runs_once_per_sample_actions(fx):
    model, params, ref = fx["model"], fx["params"], fx["ref"]
    calls = {"factory": 0, "hook": 0}

    def factory(prefix):
        calls["factory"] += 1
        # Anything derived from the prefix is computed here once, before the flow loop.
        pooled = jnp.mean(prefix.image_tokens, axis=(1, 2))[:, None, : model.config.action_expert.width]

        def hook(j, h):
            calls["hook"] += 1
            return h + 0.0 * pooled

        return hook

    sample = jax.jit(lambda p, o, n: model.sample_actions(p, None, o, noise=n, hook_factory=factory, hook_layers=(2,)))
    out = sample(params, fx["obs"], ref["noise"])
    np.testing.assert_allclose(out, ref["sample_actions"], rtol=0, atol=1e-5 * np.abs(ref["sample_actions"]).max())
    assert calls == {"factory": 1, "hook": 1}  # traced once: the loop body holds the hook once
    jaxpr = jax.make_jaxpr(lambda p, o, n: model.sample_actions(p, None, o, noise=n, hook_factory=factory,
                                                                 hook_layers=(2,)))(params, fx["obs"], ref["noise"])
    loops = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "while"]
    assert len(loops) == 1


def test_hook_layers_are_validated(mixture_case):
    case = mixture_case
    mix = case["mix"]
    for bad in ((), (3, 1), (6,), (-1,)):
        with pytest.raises(ValueError, match="hook_layers"):
            mix(case["params"], [case["prefix"], case["suffix"]], case["positions"], case["mask"],
                [None, case["cond"]], expert_hook=lambda j, h: h, hook_layers=bad)
    with pytest.raises(ValueError, match="expert_hook at site 0 returned"):
        mix(case["params"], [case["prefix"], case["suffix"]], case["positions"], case["mask"],
            [None, case["cond"]], expert_hook=lambda j, h: h[:, :1], hook_layers=(0,))


# --------------------------------------------------------------------------------------------------
# Other sizes openpi allows: full multi-head attention (qkv_einsum), bf16 activations, fresh init


def _tiny_config(num_kv_heads: int, dtype: str) -> Pi05Config:
    return Pi05Config(
        paligemma=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=num_kv_heads, head_dim=8),
        action_expert=GemmaConfig(width=16, depth=2, mlp_dim=32, num_heads=2, num_kv_heads=num_kv_heads, head_dim=8),
        siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=(14, 14)),
        action_dim=8,
        action_horizon=4,
        max_token_len=6,
        vocab_size=50,
        dtype=dtype,
        image_resolution=(28, 28),
    )


def _tiny_obs(cfg: Pi05Config, key) -> Observation:
    ks = jax.random.split(key, len(cfg.image_keys) + 1)
    images = {c: jax.random.uniform(k, (2, *cfg.image_resolution, 3), minval=-1, maxval=1) for c, k in zip(cfg.image_keys, ks, strict=False)}
    prompt = jax.random.randint(ks[-1], (2, cfg.max_token_len), 0, cfg.vocab_size)
    return Observation(images=images, image_masks={c: jnp.ones((2,), bool) for c in cfg.image_keys},
                       state=jnp.zeros((2, cfg.action_dim)), tokenized_prompt=prompt,
                       tokenized_prompt_mask=jnp.arange(cfg.max_token_len)[None].repeat(2, 0) < 4)


def test_multi_head_attention_and_bf16_activations():
    cfg32 = _tiny_config(num_kv_heads=2, dtype="float32")  # num_kv_heads == num_heads: fused qkv_einsum
    model32 = Pi05(cfg32)
    params = _random_params(model32.abstract_params(), seed=2)
    flat = flatten_params(params)
    assert flat["PaliGemma/llm/layers/attn/qkv_einsum/w"].shape == (2, 3, 2, 32, 8)
    assert flat["PaliGemma/llm/layers/attn/qkv_einsum_1/w"].shape == (2, 3, 2, 16, 8)
    assert "PaliGemma/llm/layers/attn/q_einsum/w" not in flat
    obs = _tiny_obs(cfg32, jax.random.key(2))
    noise = jax.random.normal(jax.random.key(3), (2, 4, 8))
    model16 = Pi05(dataclasses.replace(cfg32, dtype="bfloat16"))

    def run(model):
        @jax.jit
        def f(params, obs, noise):
            actions = model.sample_actions(params, None, obs, num_steps=3, noise=noise)
            loss = model.compute_loss(params, jax.random.key(7), obs, noise)
            return actions, loss

        return f(params, obs, noise)

    a32, l32 = run(model32)
    a16, l16 = run(model16)
    assert a16.dtype == jnp.float32 and l16.dtype == jnp.float32  # heads promote to the f32 params
    assert np.all(np.isfinite(a16)) and np.all(np.isfinite(l16))
    # bf16 activations track f32 to bf16 precision (8 mantissa bits) through 2 layers and 3 flow steps.
    assert np.abs(np.asarray(a16) - np.asarray(a32)).max() < 0.05 * np.abs(np.asarray(a32)).max()
    assert np.abs(np.asarray(l16) - np.asarray(l32)).max() < 0.05 * np.abs(np.asarray(l32)).max()


def test_fresh_init_matches_openpi_zero_inits():
    cfg = _tiny_config(num_kv_heads=1, dtype="float32")
    model = Pi05(cfg)
    params = jax.jit(model.init)(jax.random.key(0))
    abstract = model.abstract_params()
    assert jax.tree.structure(params) == jax.tree.structure(abstract)
    assert all(a.shape == b.shape and a.dtype == b.dtype for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(abstract), strict=True))
    flat = flatten_params(params)
    # openpi zero-initialises the SigLIP head, every RMSNorm scale and the adaRMS modulation.
    for path in ("PaliGemma/img/head/kernel", "PaliGemma/llm/layers/pre_attention_norm/scale",
                 "PaliGemma/llm/layers/pre_ffw_norm_1/Dense_0/kernel", "PaliGemma/llm/final_norm_1/Dense_0/bias"):
        assert not np.any(np.asarray(flat[path])), path
    w = np.asarray(flat["PaliGemma/llm/layers/mlp/gating_einsum"])
    assert w.shape == (2, 2, 32, 64) and not np.array_equal(w[0], w[1])  # layers drawn independently


def test_training_augmentation():
    """compute_loss(train=True) augments images from the preprocess key as openpi does (augmax)."""
    import augmax

    cfg = dataclasses.replace(_tiny_config(num_kv_heads=1, dtype="float32"), image_resolution=(56, 56))
    obs = _tiny_obs(cfg, jax.random.key(4))
    rng = jax.random.key(5)
    out = jax.jit(lambda o, r: preprocess_observation(o, cfg, rng=r, train=True))(obs, rng)
    # Wrist cameras: colour jitter only, one key per example from split(rng, B) (the same for every camera).
    jitter = augmax.Chain(augmax.ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5))
    wrist = obs.images["left_wrist_0_rgb"]
    expected = jax.jit(jax.vmap(jitter))(jax.random.split(rng, 2), wrist / 2.0 + 0.5) * 2.0 - 1.0
    np.testing.assert_allclose(out.images["left_wrist_0_rgb"], expected, atol=1e-6)
    base = np.asarray(out.images["base_0_rgb"])
    assert base.shape == (2, 56, 56, 3) and np.abs(base - np.asarray(obs.images["base_0_rgb"])).max() > 0.1
    with pytest.raises(ValueError, match="needs an rng"):
        preprocess_observation(obs, cfg, train=True)
    model = Pi05(cfg)
    params = _random_params(model.abstract_params(), seed=3)
    actions = jax.random.normal(jax.random.key(6), (2, cfg.action_horizon, cfg.action_dim))
    losses = jax.jit(lambda p, o, a: (model.compute_loss(p, rng, o, a, train=True), model.compute_loss(p, rng, o, a)))
    train_loss, eval_loss = losses(params, obs, actions)
    assert np.all(np.isfinite(train_loss)) and np.abs(np.asarray(train_loss) - np.asarray(eval_loss)).max() > 1e-4


def test_sample_actions_chunked_on_cpu_computes_the_whole_batch_result(fx):
    """On CPU `sample_actions` runs SigLIP one example at a time and the prefix attention in chunks of
    examples (`Pi05.cpu_sample_chunk_bytes`; the fixture's batch of 2 is over the budget): the same actions
    as the whole batch at once, from less temporary memory (what keeps a served batch from costing more
    per request than a lone call)."""
    model, params, ref = fx["model"], fx["params"], fx["ref"]
    assert model._sample_llm._attention_rows(2, 4 * 816 * 816) == 1
    args = (params, fx["obs"], ref["noise"])
    compiled = {}
    for name, m in (("chunked", model), ("whole", dataclasses.replace(model, cpu_sample_chunk_bytes=None))):
        compiled[name] = jax.jit(lambda p, o, n, m=m: m.sample_actions(p, None, o, noise=n)).lower(*args).compile()
    chunked, whole = (np.asarray(compiled[k](*args)) for k in ("chunked", "whole"))
    scale = np.abs(ref["sample_actions"]).max()
    np.testing.assert_allclose(chunked, whole, rtol=0, atol=1e-5 * scale)
    np.testing.assert_allclose(chunked, ref["sample_actions"], rtol=0, atol=1e-5 * scale)
    temp = {k: c.memory_analysis().temp_size_in_bytes for k, c in compiled.items()}
    assert temp["chunked"] < temp["whole"], temp
