"""pi0.5 (openpi `Pi0` with `pi05=True`): prefix/suffix embedding, velocity, flow-matching loss, sampling.

The model is a stateless frozen dataclass; every method takes openpi's pure parameter dict
(`PaliGemma/llm`, `PaliGemma/img`, `action_in_proj`, `time_mlp_in`, `time_mlp_out`, `action_out_proj`)
and is pure, so callers `jax.jit` it (or a function around it) themselves.

Token layout. Prefix = each camera's SigLIP tokens in `config.image_keys` order (valid where that
camera's mask is True), then the prompt tokens (valid where the prompt mask is True); all prefix tokens
attend to each other. Suffix = the `action_horizon` action tokens; the first carries the
autoregressive flag, so the prefix never sees the suffix while the actions see each other and the
prefix. Positions are `cumsum(valid) - 1` over the sequence.

Flow matching uses openpi's convention: t = 1 is noise, t = 0 the data. x_t = t·noise + (1-t)·actions,
target u = noise - actions, and sampling integrates dx/dt = v from t = 1 to 0 with Euler steps.

Action-expert hook (ARCHITECTURE.md contract 3). `compute_loss`, `loss_from_noise`, `velocity` and
`sample_actions` take `hook_layers` and a `hook_factory(prefix) -> expert_hook`; the factory is called
once per call with the `Prefix` (which carries the SigLIP image tokens per camera, so an encoder can read
them without a second SigLIP pass) and its hook then runs after those action-expert layers in every
forward (once per flow step in sampling, reusing whatever the factory precomputed).

Action-expert output hook. The same functions also take `output_hook_factory(prefix, prefix_out) ->
output_hook`, where `prefix_out` is PaliGemma's final-normed output over the prefix tokens: the hook maps
the action expert's final-normed output (B, S, E) to a same-shaped one right before `action_out_proj`.
The factory is called once per call (in sampling on the prefix pass that fills the KV cache, so its work
is shared by every flow step); the hook runs in every forward.

Einsum/shape legend:
    B batch      P prefix tokens    S suffix (action) tokens = H_a    C cameras    N image tokens/camera
    W PaliGemma width   E action-expert width   A action dim   L layers
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from openpi_bridge import batched_random
from openpi_bridge.batched_random import batched_init
from openpi_bridge.config import Pi05Config
from openpi_bridge.gemma import ExpertHook, GemmaMixture, KVCache, Params, split_groups
from openpi_bridge.observation import Observation, preprocess_observation
from openpi_bridge.siglip import Siglip

# Sin-cos time embedding periods (openpi: sensitivity over t in [0, 1]).
TIME_MIN_PERIOD = 4e-3
TIME_MAX_PERIOD = 4.0
# Flow-matching time distribution of the loss: Beta(1.5, 1) squeezed into [0.001, 1].
TIME_BETA = (1.5, 1.0)
TIME_SCALE, TIME_OFFSET = 0.999, 0.001
# `sample_actions` on CPU: the prefix attention runs in chunks of examples whose float32 logits fit
# this many bytes (`GemmaMixture.cpu_attention_chunk_bytes`) and SigLIP one example's cameras at a time.
CPU_SAMPLE_CHUNK_BYTES = 16 * 2**20

HookFactory = Callable[["Prefix"], ExpertHook]
# output_hook(action-expert final output (B, S, E)) -> same shape and dtype, applied before action_out_proj.
OutputHook = Callable[[Array], Array]
OutputHookFactory = Callable[["Prefix", Array], OutputHook]


@struct.dataclass
class Prefix:
    """The embedded prefix, plus the per-camera image tokens it was built from."""

    tokens: Float[Array, "B P W"]
    input_mask: Bool[Array, "B P"]
    ar_mask: Bool[Array, " P"]
    image_tokens: Float[Array, "B C N W"]  # SigLIP tokens (after the head), cameras in config order
    image_masks: Bool[Array, "B C"]


@struct.dataclass
class Suffix:
    tokens: Float[Array, "B S E"]
    input_mask: Bool[Array, "B S"]
    ar_mask: Bool[Array, " S"]
    adarms_cond: Float[Array, "B E"]  # the time condition of the action expert's adaRMS


@struct.dataclass
class JointOutput:
    """Everything one joint prefix+suffix forward (the training pass) produces."""

    prefix_out: Float[Array, "B P W"]
    suffix_out: Float[Array, "B S E"]
    v_t: Float[Array, "B S A"]
    suffix: Suffix
    attn_mask: Bool[Array, "B P+S P+S"]
    positions: Int[Array, "B P+S"]


def make_attn_mask(input_mask: Bool[Array, "B T"], ar_mask: Bool[Array, " T"]) -> Bool[Array, "B T T"]:
    """Token q may attend to token k iff cumsum(ar)[k] <= cumsum(ar)[q] and both are valid.

    Worked example: ar = [0 0 0 1 0 0] makes the first three tokens one bidirectional block and the
    last three a second block that sees the first (prefix-LM), which is pi0.5's prefix/suffix split.
    """
    ar = jnp.broadcast_to(ar_mask, input_mask.shape)
    cumsum = jnp.cumsum(ar, axis=1)
    causal = cumsum[:, None, :] <= cumsum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return causal & valid


def posemb_sincos(t: Float[Array, " B"], dim: int, min_period: float, max_period: float) -> Float[Array, "B {dim}"]:
    """Sine half then cosine half of t / period * 2π, periods geometric in [min_period, max_period]."""
    if dim % 2:
        raise ValueError(f"time embedding width must be even, got {dim}")
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    angle = jnp.einsum("i,j->ij", t, 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], axis=-1)


def param_groups(params: Params) -> dict[str, Params]:
    """pi0.5's parameters by component: SigLIP, token embedder, PaliGemma layers, action expert, heads.

    Works on arrays and on `jax.ShapeDtypeStruct`s; every leaf lands in exactly one group.
    """
    llm = dict(params["PaliGemma"]["llm"])
    embedder = llm.pop("embedder")
    paligemma, action_expert = split_groups(llm, 2)
    groups = {"siglip": params["PaliGemma"]["img"], "embedder": embedder, "paligemma": paligemma, "action_expert": action_expert}
    groups.update({k: v for k, v in params.items() if k != "PaliGemma"})
    return groups


def _linear(p: Params, x: Array) -> Array:
    """nnx.Linear: inputs and weights promoted to a common dtype, x @ kernel + bias."""
    dtype = jnp.result_type(x, p["kernel"], p["bias"])
    return jnp.dot(x.astype(dtype), p["kernel"].astype(dtype)) + p["bias"].astype(dtype)


def _init_linear(rng: jax.Array, d_in: int, d_out: int, dtype: Any) -> Params:
    return {"kernel": nn.initializers.lecun_normal()(rng, (d_in, d_out), dtype), "bias": jnp.zeros((d_out,), dtype)}


@dataclasses.dataclass(frozen=True)
class Pi05:
    """pi0.5 as openpi computes it. `remat` recomputes layers in the backward pass (as openpi does).

    `cpu_sample_chunk_bytes`: how `sample_actions` runs its prefix pass on CPU for a batch of several
    examples: SigLIP one example (its cameras) at a time and the prefix attention in chunks of examples
    whose float32 logits fit this many bytes, each a `lax.map` over the batch. The same products per
    example, only fewer at once: XLA on CPU gives each large temporary fresh, page-faulting memory on
    every call, so without it a batch of 16 costs more than 16 single calls. None: the whole batch at
    once. Other platforms, and the training functions, always run the whole batch at once.
    """

    config: Pi05Config
    remat: bool = True
    cpu_sample_chunk_bytes: int | None = CPU_SAMPLE_CHUNK_BYTES

    # ---------------------------------------------------------------------------------------------
    # Components and parameters

    @functools.cached_property
    def llm(self) -> GemmaMixture:
        c = self.config
        return GemmaMixture(
            configs=(c.paligemma, c.action_expert),
            adarms_cond_dims=(None, c.action_expert.width),
            vocab_size=c.vocab_size,
            embed_dtype=c.dtype,
            remat=self.remat,
        )

    @functools.cached_property
    def _sample_llm(self) -> GemmaMixture:
        """`llm` as `sample_actions` runs it (the prefix attention chunked on CPU)."""
        return dataclasses.replace(self.llm, cpu_attention_chunk_bytes=self.cpu_sample_chunk_bytes)

    @functools.cached_property
    def img(self) -> Siglip:
        c = self.config
        return Siglip(config=c.siglip, out_width=c.paligemma.width, dtype_mm=c.dtype, remat=self.remat)

    @batched_init
    def init(self, rng: jax.Array) -> Params:
        """Fresh parameters in `config.param_dtype` with openpi's initializers (openpi's tree layout)."""
        c = self.config
        dtype = jnp.dtype(c.param_dtype)
        k_llm, k_img, k_in, k_tin, k_tout, k_out = jax.random.split(rng, 6)
        image = jnp.zeros((1, *c.image_resolution, 3), jnp.float32)
        img = self.img.init(k_img, image)["params"]
        img = jax.tree.map(lambda p: p.astype(dtype), img)
        e = c.action_expert.width
        return {
            "PaliGemma": {"llm": self.llm.init(k_llm, dtype), "img": img},
            "action_in_proj": _init_linear(k_in, c.action_dim, e, dtype),
            "time_mlp_in": _init_linear(k_tin, e, e, dtype),
            "time_mlp_out": _init_linear(k_tout, e, e, dtype),
            "action_out_proj": _init_linear(k_out, e, c.action_dim, dtype),
        }

    def abstract_params(self) -> Params:
        """The parameter tree as `jax.ShapeDtypeStruct`s (shape evaluation only, nothing allocated)."""
        return batched_random.eval_shape(self.init, jax.random.key(0))

    # ---------------------------------------------------------------------------------------------
    # Embedding

    def embed_images(
        self, params: Params, obs: Observation, *, cpu_per_example: bool = False
    ) -> tuple[Float[Array, "B C N W"], Bool[Array, "B C"]]:
        """SigLIP tokens of every camera in one batched pass, and the camera masks.

        `obs` must already be preprocessed (`preprocess_observation`). `cpu_per_example`: on CPU, one
        pass per example (over its cameras) in a `lax.map` instead (see `cpu_sample_chunk_bytes`).
        """
        keys = self.config.image_keys
        images = jnp.stack([obs.images[k] for k in keys], axis=0)  # C B h w 3
        c, b = images.shape[:2]
        img_params = {"params": params["PaliGemma"]["img"]}

        def encode(images):  # C B h w 3 -> B C N W
            c, b = images.shape[:2]
            tokens = self.img.apply(img_params, images.reshape(c * b, *images.shape[2:]))
            return tokens.reshape(c, b, *tokens.shape[1:]).swapaxes(0, 1)

        if cpu_per_example and b > 1:
            tokens = jax.lax.platform_dependent(
                images,
                cpu=lambda x: jax.lax.map(lambda e: encode(e[:, None])[0], x.swapaxes(0, 1)),
                default=encode,
            )
        else:
            tokens = encode(images)
        masks = jnp.stack([obs.image_masks[k] for k in keys], axis=1)  # B C
        return tokens, masks

    def embed_prefix(
        self,
        params: Params,
        obs: Observation,
        *,
        image_tokens: tuple[Array, Array] | None = None,
        cpu_per_example: bool = False,
    ) -> Prefix:
        """Image tokens of each camera then the prompt embedding, with validity and autoregressive masks.

        `obs` must already be preprocessed. `image_tokens` = precomputed `embed_images(params, obs)`.
        """
        if image_tokens is None:
            image_tokens = self.embed_images(params, obs, cpu_per_example=cpu_per_example)
        tokens_img, masks_img = image_tokens
        b, c, n, w = tokens_img.shape
        parts = [tokens_img.reshape(b, c * n, w)]
        valid = [jnp.repeat(masks_img, n, axis=1)]
        if obs.tokenized_prompt is not None:
            parts.append(self.llm.embed(params["PaliGemma"]["llm"], obs.tokenized_prompt))
            valid.append(obs.tokenized_prompt_mask)
        tokens = jnp.concatenate([p.astype(parts[-1].dtype) for p in parts], axis=1)
        input_mask = jnp.concatenate(valid, axis=1)
        ar_mask = jnp.zeros((tokens.shape[1],), jnp.bool_)
        return Prefix(tokens=tokens, input_mask=input_mask, ar_mask=ar_mask, image_tokens=tokens_img, image_masks=masks_img)

    def embed_suffix(self, params: Params, x_t: Float[Array, "B S A"], time: Float[Array, " B"]) -> Suffix:
        """Action tokens from x_t, and the adaRMS time condition: sincos(t) -> MLP -> swish, twice."""
        self._check_actions("x_t", x_t)
        if time.shape != (x_t.shape[0],):
            raise ValueError(f"time: expected shape ({x_t.shape[0]},) (one flow time per example), got {tuple(time.shape)}")
        e = self.config.action_expert.width
        action_tokens = _linear(params["action_in_proj"], x_t)
        cond = posemb_sincos(time, e, TIME_MIN_PERIOD, TIME_MAX_PERIOD)
        cond = nn.swish(_linear(params["time_mlp_in"], cond))
        cond = nn.swish(_linear(params["time_mlp_out"], cond))
        s = action_tokens.shape[1]
        input_mask = jnp.ones(action_tokens.shape[:2], jnp.bool_)
        ar_mask = jnp.arange(s) == 0  # the first action token starts a new attention block
        return Suffix(tokens=action_tokens, input_mask=input_mask, ar_mask=ar_mask, adarms_cond=cond)

    # ---------------------------------------------------------------------------------------------
    # Forward passes

    def _check_actions(self, name: str, x: Array) -> None:
        c = self.config
        if x.ndim != 3 or x.shape[1:] != (c.action_horizon, c.action_dim):
            raise ValueError(f"{name}: expected shape (B, {c.action_horizon}, {c.action_dim}), got {tuple(x.shape)}")

    def _velocity_head(self, params: Params, suffix_out: Array, output_hook: OutputHook | None = None) -> Array:
        if output_hook is not None:
            out = output_hook(suffix_out)
            if out.shape != suffix_out.shape or out.dtype != suffix_out.dtype:
                raise ValueError(
                    f"output_hook returned {out.shape} {out.dtype}; expected the input's {suffix_out.shape} {suffix_out.dtype}"
                )
            suffix_out = out
        return _linear(params["action_out_proj"], suffix_out[:, -self.config.action_horizon :])

    def joint_forward(
        self,
        params: Params,
        prefix: Prefix,
        x_t: Float[Array, "B S A"],
        time: Float[Array, " B"],
        *,
        expert_hook: ExpertHook | None = None,
        hook_layers: tuple[int, ...] = (),
        output_hook_factory: OutputHookFactory | None = None,
    ) -> JointOutput:
        """One pass over prefix and suffix together, no KV cache (openpi's training forward)."""
        self._check_actions("x_t", x_t)
        suffix = self.embed_suffix(params, x_t, time)
        input_mask = jnp.concatenate([prefix.input_mask, suffix.input_mask], axis=1)
        ar_mask = jnp.concatenate([prefix.ar_mask, suffix.ar_mask], axis=0)
        attn_mask = make_attn_mask(input_mask, ar_mask)
        positions = jnp.cumsum(input_mask, axis=1) - 1
        (prefix_out, suffix_out), _ = self.llm(
            params["PaliGemma"]["llm"],
            [prefix.tokens, suffix.tokens],
            positions,
            attn_mask,
            [None, suffix.adarms_cond],
            expert_hook=expert_hook,
            hook_layers=hook_layers,
        )
        output_hook = None if output_hook_factory is None else output_hook_factory(prefix, prefix_out)
        v_t = self._velocity_head(params, suffix_out, output_hook)
        return JointOutput(
            prefix_out=prefix_out, suffix_out=suffix_out, v_t=v_t, suffix=suffix, attn_mask=attn_mask, positions=positions
        )

    def prefix_forward(
        self, params: Params, prefix: Prefix, *, sampling: bool = False
    ) -> tuple[Float[Array, "B P W"], KVCache]:
        """PaliGemma's final-normed output over the prefix, and the KV cache of the same pass
        (`sampling`: attention chunked on CPU as `sample_actions` runs it)."""
        attn_mask = make_attn_mask(prefix.input_mask, prefix.ar_mask)
        positions = jnp.cumsum(prefix.input_mask, axis=1) - 1
        llm = self._sample_llm if sampling else self.llm
        (prefix_out, _), kv_cache = llm(params["PaliGemma"]["llm"], [prefix.tokens, None], positions, attn_mask)
        return prefix_out, kv_cache

    def prefix_kv_cache(self, params: Params, prefix: Prefix, *, sampling: bool = False) -> KVCache:
        """(k, v) of every prefix token at every layer: (L, B, P, K, H) each, k after RoPE."""
        return self.prefix_forward(params, prefix, sampling=sampling)[1]

    def velocity_cached(
        self,
        params: Params,
        prefix_mask: Bool[Array, "B P"],
        kv_cache: KVCache,
        x_t: Float[Array, "B S A"],
        time: Float[Array, " B"],
        *,
        expert_hook: ExpertHook | None = None,
        hook_layers: tuple[int, ...] = (),
        output_hook: OutputHook | None = None,
    ) -> Float[Array, "B S A"]:
        """v(x_t, t) from the suffix alone, attending to the cached prefix keys/values."""
        suffix = self.embed_suffix(params, x_t, time)
        s = suffix.tokens.shape[1]
        suffix_attn = make_attn_mask(suffix.input_mask, suffix.ar_mask)  # B S S
        prefix_attn = jnp.broadcast_to(prefix_mask[:, None, :], (prefix_mask.shape[0], s, prefix_mask.shape[1]))
        full_mask = jnp.concatenate([prefix_attn, suffix_attn], axis=-1)  # B S P+S
        positions = jnp.sum(prefix_mask, axis=-1)[:, None] + jnp.cumsum(suffix.input_mask, axis=-1) - 1
        (_, suffix_out), _ = self.llm(
            params["PaliGemma"]["llm"],
            [None, suffix.tokens],
            positions,
            full_mask,
            [None, suffix.adarms_cond],
            kv_cache=kv_cache,
            expert_hook=expert_hook,
            hook_layers=hook_layers,
        )
        return self._velocity_head(params, suffix_out, output_hook)

    # ---------------------------------------------------------------------------------------------
    # Public model functions (observations are validated and preprocessed here)

    def _prefix_and_hook(self, params, obs, hook_factory, *, rng=None, train=False, sampling=False):
        obs = preprocess_observation(obs, self.config, rng=rng, train=train)
        prefix = self.embed_prefix(params, obs, cpu_per_example=sampling and self.cpu_sample_chunk_bytes is not None)
        hook = None if hook_factory is None else hook_factory(prefix)
        return prefix, hook

    def velocity(
        self,
        params: Params,
        obs: Observation,
        x_t: Float[Array, "B S A"],
        time: Float[Array, " B"],
        *,
        hook_factory: HookFactory | None = None,
        hook_layers: tuple[int, ...] = (),
        output_hook_factory: OutputHookFactory | None = None,
    ) -> Float[Array, "B S A"]:
        """v(x_t, t | obs) from one joint forward."""
        prefix, hook = self._prefix_and_hook(params, obs, hook_factory)
        return self.joint_forward(
            params, prefix, x_t, time, expert_hook=hook, hook_layers=hook_layers, output_hook_factory=output_hook_factory
        ).v_t

    def loss_from_noise(
        self,
        params: Params,
        obs: Observation,
        actions: Float[Array, "B S A"],
        noise: Float[Array, "B S A"],
        time: Float[Array, " B"],
        *,
        hook_factory: HookFactory | None = None,
        hook_layers: tuple[int, ...] = (),
        train: bool = False,
        preprocess_rng: jax.Array | None = None,
        output_hook_factory: OutputHookFactory | None = None,
    ) -> Float[Array, "B S"]:
        """Flow-matching loss for given noise and time: mean over A of (v(x_t, t) - (noise - actions))².

        `train=True` augments the images as openpi does, drawing from `preprocess_rng`.
        """
        self._check_actions("actions", actions)
        self._check_actions("noise", noise)
        t = time[:, None, None]
        x_t = t * noise + (1 - t) * actions
        u_t = noise - actions
        prefix, hook = self._prefix_and_hook(params, obs, hook_factory, rng=preprocess_rng, train=train)
        v_t = self.joint_forward(
            params, prefix, x_t, time, expert_hook=hook, hook_layers=hook_layers, output_hook_factory=output_hook_factory
        ).v_t
        return jnp.mean(jnp.square(v_t - u_t), axis=-1)

    def draw_noise_and_time(
        self, rng: jax.Array, actions: Float[Array, "B S A"]
    ) -> tuple[Float[Array, "B S A"], Float[Array, " B"]]:
        """The noise and time `compute_loss(rng, ...)` uses, drawn exactly as openpi draws them."""
        _, noise_rng, time_rng = jax.random.split(rng, 3)
        noise = jax.random.normal(noise_rng, actions.shape)
        time = jax.random.beta(time_rng, *TIME_BETA, actions.shape[:-2]) * TIME_SCALE + TIME_OFFSET
        return noise, time

    def compute_loss(
        self,
        params: Params,
        rng: jax.Array,
        obs: Observation,
        actions: Float[Array, "B S A"],
        *,
        hook_factory: HookFactory | None = None,
        hook_layers: tuple[int, ...] = (),
        train: bool = False,
        output_hook_factory: OutputHookFactory | None = None,
    ) -> Float[Array, "B S"]:
        """openpi's `compute_loss(rng, obs, actions, train=...)`: the key is split into (preprocess,
        noise, time); noise ~ N(0, 1), t ~ Beta(1.5, 1)·0.999 + 0.001 per example; loss per (B, S).
        With `train=True` the images are augmented from the preprocess key, as openpi does.
        """
        self._check_actions("actions", actions)
        preprocess_rng = jax.random.split(rng, 3)[0]
        noise, time = self.draw_noise_and_time(rng, actions)
        return self.loss_from_noise(
            params, obs, actions, noise, time, hook_factory=hook_factory, hook_layers=hook_layers,
            train=train, preprocess_rng=preprocess_rng, output_hook_factory=output_hook_factory,
        )

    def sample_actions(
        self,
        params: Params,
        rng: jax.Array,
        obs: Observation,
        *,
        num_steps: int = 10,
        noise: Float[Array, "B S A"] | None = None,
        hook_factory: HookFactory | None = None,
        hook_layers: tuple[int, ...] = (),
        hook_per_step: bool = False,
        output_hook_factory: OutputHookFactory | None = None,
    ) -> Float[Array, "B S A"]:
        """Euler integration of the flow from t = 1 (noise) to t = 0 with the prefix KV cache.

        The prefix (and `hook_factory(prefix)`) is computed once; each of the `num_steps` steps runs
        only the suffix against the cached prefix keys/values. `hook_per_step=True` calls the factory
        inside every step instead (only to measure what computing it once saves). On CPU the prefix
        pass of a batch runs in chunks of examples (`cpu_sample_chunk_bytes`).
        """
        if not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
        c = self.config
        b = obs.state.shape[0]
        if noise is None:
            noise = jax.random.normal(rng, (b, c.action_horizon, c.action_dim))
        self._check_actions("noise", noise)
        prefix, hook = self._prefix_and_hook(params, obs, None if hook_per_step else hook_factory, sampling=True)
        if output_hook_factory is None:
            kv_cache = self.prefix_kv_cache(params, prefix, sampling=True)
            output_hook = None
        else:
            prefix_out, kv_cache = self.prefix_forward(params, prefix, sampling=True)
            output_hook = output_hook_factory(prefix, prefix_out)
        dt = -1.0 / num_steps

        def step(carry):
            x_t, time = carry
            step_hook = hook
            if hook_per_step and hook_factory is not None:
                # Tie the prefix to the loop carry: otherwise XLA hoists the loop-invariant factory
                # work out of the while loop and "per step" silently becomes "once".
                step_prefix, _ = jax.lax.optimization_barrier((prefix, x_t))
                step_hook = hook_factory(step_prefix)
            v_t = self.velocity_cached(
                params,
                prefix.input_mask,
                kv_cache,
                x_t,
                jnp.broadcast_to(time, (b,)),
                expert_hook=step_hook,
                hook_layers=hook_layers,
                output_hook=output_hook,
            )
            return x_t + dt * v_t, time + dt

        def cond(carry):
            # Stop once t has passed 0; the half-step margin absorbs float error in the time updates.
            return carry[1] >= -dt / 2

        x_0, _ = jax.lax.while_loop(cond, step, (noise, jnp.asarray(1.0, jnp.float32)))
        return x_0
