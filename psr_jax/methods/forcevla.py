"""ForceVLA-pi0.5: ForceVLA's force-aware expert routing (FVLMoE) on the pi0.5 backbone.

What ForceVLA's public code does (github.com/ZihuatanejoYu/ForceVLA, `src/openpi/models/pi0_guidance.py`
and `limoe_simple.py`; read to learn the math, nothing copied), and what the paper keeps ("we replace only
its original pi0 backbone while retaining its complete force-aware expert-routing mechanism"):

    f      = force_in_proj(F/T now)                                 one force token [B, 1, W]
    x      = [prefix_out ; f]                                       PaliGemma's final prefix output + f
    x      = x + MHA(LN(x));  x = x + MLP(LN(x))                    one pre-LN encoder block (width W)
    x      = x + MoE(x)                                             LIMoE layer: top-1 of 4 ReLU experts
    y      = out_proj(x)                                            W -> action-expert width E
    v_t    = action_out_proj(suffix_out + y[:, -S:])                the last S tokens, added position-wise

Constants from its code: 4 experts, top-1 (`LIMoEBlock(num_experts=4, num_top_k=1)`), encoder heads =
PaliGemma's heads, encoder MLP width = PaliGemma's width; the MoE is flaxformer's `MoeLayer` with a
`TokensChooseScatterRouter` (batch-prioritized routing, router weights with bias, N(0, 0.02) kernel,
float32), `max_group_size=16`, capacity factor 1.0, `min_expert_capacity=4`; the experts are flaxformer
`MlpBlock`s (ReLU, biases, 2048 hidden = Gemma-2B's width). The auxiliary MoE losses are sown but never
added to the training loss, and the module is always called with `deterministic=True` (no dropout, no
router jitter), so neither is here. Where we depart from it (docs/baselines.md says why):
  * F/T: its state slice `state[:, 7:13]` (one 6-axis sensor) becomes the current frame of all C_ft
    channels (the last valid history frame, already normalized by the loader);
  * padding: its router detects padding by |x| > 0, which never fires on prefix outputs; we route only
    valid prefix tokens (the prompt's padding takes no capacity and gets no MoE output);
  * sampling: its sampler drops the last prefix token before appending f (so training and sampling
    align the S output tokens differently); we use the training alignment in both;
  * the encoder's attention masks padded prefix tokens as *keys* (its `MultiHeadDotProductAttention` has no
    mask); every query row, the prompt's padding included, attends to the valid tokens and the force token,
    so each of the last S rows (most of them prompt padding) carries F/T into the action expert, as in its
    code. Masking padded *query* rows as well (our first version) left those rows a uniform average over
    every token, padding included, so F/T reached them only at weight 1/T;
  * `out_init`: "xavier_uniform" (its code, the default) or "zeros" (identity at init, for tests and
    for starting exactly at the loaded pi0.5).
The whole head is computed once per request in sampling (its code recomputes the same value per step).

Einsum legend:
    B batch    T head tokens = prefix tokens + 1    W PaliGemma width    E action-expert width
    g routing groups   s tokens per group   e experts   c expert capacity   f expert hidden
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from openpi_bridge.batched_random import batched_init
from openpi_bridge.config import Pi05Config
from openpi_bridge.pi05 import Prefix
from psr_jax import moe
from psr_jax.history import last_observed
from psr_jax.methods.base import OutputHeadMethod, Params, SensorSpec, record

NAME = "forcevla"


@dataclasses.dataclass(frozen=True)
class FVLMoEConfig:
    """The force-aware MoE head; every constant is ForceVLA's unless marked "our choice"."""

    num_experts: int = 4  # ForceVLA: LIMoEBlock(num_experts=4)
    top_k: int = 1  # ForceVLA: LIMoEBlock(num_top_k=1)
    max_group_size: int = 16  # ForceVLA: MoeLayer(max_group_size=16)
    capacity_factor: float = 1.0  # ForceVLA: train and eval capacity factor 1.0
    min_expert_capacity: int = 4  # flaxformer MoeLayer default, kept by ForceVLA
    # flaxformer MlpBlock's default 2048 hidden units, which is Gemma-2B's width; None = the PaliGemma width
    # (our choice: identical at paper size, and it scales with a smaller backbone).
    expert_hidden: int | None = None
    out_init: Literal["xavier_uniform", "zeros"] = "xavier_uniform"  # ForceVLA: xavier_uniform

    def __post_init__(self):
        if not 1 <= self.top_k <= self.num_experts:
            raise ValueError(f"forcevla.top_k must be in [1, num_experts={self.num_experts}], got {self.top_k}")
        if self.out_init not in ("xavier_uniform", "zeros"):
            raise ValueError(f"forcevla.out_init must be 'xavier_uniform' or 'zeros', got {self.out_init!r}")


@dataclasses.dataclass(frozen=True)
class ForceVLAConfig:
    pi05: Pi05Config
    sensors: SensorSpec
    head: FVLMoEConfig = dataclasses.field(default_factory=FVLMoEConfig)

    def replace(self, **changes: Any) -> ForceVLAConfig:
        return dataclasses.replace(self, **changes)


def num_groups(num_tokens: int, max_group_size: int, num_experts: int) -> int:
    """flaxformer's group count: the least n >= max(tokens // max_group_size, e) with tokens % n == 0 and
    n % e == 0 (n = tokens if none is smaller). Worked examples at ForceVLA's pi0 prefix (816 tokens + f):
    batch 32 -> 26144 = 2^5 * 19 * 43 tokens, n >= 1634: 1634 is not a multiple of 4, 3268 = 4 * 817 is,
    so 3268 groups of 8 tokens with capacity max(round(8 / 4), 4) = 4; batch 2 -> 1634 = 2 * 19 * 43 has no
    divisor that is a multiple of 4, so 1634 groups of one token (capacity 4: nothing is ever dropped)."""
    n = max(num_tokens // max_group_size, num_experts)
    while n < num_tokens and not (num_tokens % n == 0 and n % num_experts == 0):
        n += 1
    return n


def expert_capacity(tokens_per_group: int, cfg: FVLMoEConfig) -> int:
    """flaxformer: max(round(capacity_factor * tokens_per_group / e), min_expert_capacity)."""
    return max(int(round(cfg.capacity_factor * tokens_per_group / cfg.num_experts)), cfg.min_expert_capacity)


_xavier = nn.initializers.xavier_uniform()
_tiny_normal = nn.initializers.normal(stddev=1e-6)  # flaxformer / ForceVLA bias init
_expert_xavier = nn.initializers.xavier_uniform(in_axis=-2, out_axis=-1, batch_axis=(0,))


class LIMoELayer(nn.Module):
    """Top-k-of-E ReLU experts (with biases) over token groups, reusing `psr_jax.moe`'s routing."""

    cfg: FVLMoEConfig
    hidden: int

    @nn.compact
    def __call__(self, x: jax.Array, token_mask: jax.Array) -> tuple[jax.Array, moe.MoEStats]:
        b, t, w = x.shape
        c, e, f = self.cfg, self.cfg.num_experts, self.hidden
        n = b * t
        g = num_groups(n, c.max_group_size, e)
        s = n // g
        cap = expert_capacity(s, c)
        xg, mg = x.reshape(g, s, w), token_mask.reshape(g, s)
        router_w = self.param("router_kernel", nn.initializers.normal(stddev=2e-2), (w, e), jnp.float32)
        router_b = self.param("router_bias", nn.initializers.zeros, (e,), jnp.float32)
        logits = jnp.einsum("gsd,de->gse", xg.astype(jnp.float32), router_w) + router_b
        # Tokens-choose, batch-prioritized, gates = raw router probabilities (flaxformer's scatter router).
        routing = moe.route(logits, mg, c.top_k, cap, renormalize=False, confidence_priority=True)
        wi = self.param("wi", _expert_xavier, (e, w, f), jnp.float32)
        bi = self.param("bi", _tiny_normal, (e, f), jnp.float32)
        wo = self.param("wo", _expert_xavier, (e, f, w), jnp.float32)
        bo = self.param("bo", _tiny_normal, (e, w), jnp.float32)
        buffers = moe.dispatch(xg, routing, e, cap)  # [g, e, c, d]
        hidden = jax.nn.relu(jnp.einsum("gecd,edf->gecf", buffers, wi) + bi[None, :, None])
        y = jnp.einsum("gecf,efd->gecd", hidden, wo) + bo[None, :, None]
        out = moe.combine(y, routing)
        return out.reshape(b, t, w), moe.moe_stats(logits, routing, mg)


class FVLMoE(nn.Module):
    """[prefix_out ; force token] -> encoder block -> LIMoE -> projection to the action-expert width."""

    cfg: FVLMoEConfig
    num_heads: int
    expert_width: int

    @nn.compact
    def __call__(
        self, prefix_out: jax.Array, prefix_mask: jax.Array, ft_now: jax.Array
    ) -> tuple[jax.Array, moe.MoEStats]:
        w = prefix_out.shape[-1]
        force = nn.Dense(w, name="force_in_proj")(ft_now.astype(jnp.float32))[:, None, :]  # nnx.Linear init
        x = jnp.concatenate([prefix_out.astype(jnp.float32), force], axis=1)  # [B, T, W]
        mask = jnp.concatenate([prefix_mask, jnp.ones((x.shape[0], 1), jnp.bool_)], axis=1)
        y = nn.LayerNorm(name="encoder_in_norm")(x)
        y = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads, kernel_init=_xavier, force_fp32_for_softmax=True, name="attention"
        )(y, y, mask=nn.make_attention_mask(jnp.ones_like(mask), mask))  # keys only: every row sees f
        x = x + y
        y = nn.LayerNorm(name="encoder_out_norm")(x)
        y = nn.Dense(w, kernel_init=_xavier, bias_init=_tiny_normal, name="mlp_in")(y)
        y = nn.Dense(w, kernel_init=_xavier, bias_init=_tiny_normal, name="mlp_out")(nn.gelu(y))
        x = x + y
        moe_out, stats = LIMoELayer(self.cfg, self.cfg.expert_hidden or w, name="moe")(x, mask)
        x = x + moe_out
        if self.cfg.out_init == "xavier_uniform":
            kernel_init, bias_init = _xavier, _tiny_normal
        else:  # identity at init: the head adds exactly zero
            kernel_init, bias_init = nn.initializers.zeros, nn.initializers.zeros
        out = nn.Dense(self.expert_width, kernel_init=kernel_init, bias_init=bias_init, name="out_proj")(x)
        return out, stats


@dataclasses.dataclass(frozen=True)
class ForceVLA(OutputHeadMethod):
    config: ForceVLAConfig
    remat: bool = True

    name: ClassVar[str] = NAME
    key: ClassVar[str | None] = NAME
    route_loss_weight: ClassVar[float] = 0.0  # ForceVLA's loss is the flow-matching loss alone

    @property
    def head(self) -> FVLMoE:
        p = self.config.pi05
        return FVLMoE(self.config.head, num_heads=p.paligemma.num_heads, expert_width=p.action_expert.width)

    def _example(self, batch: int = 1):
        p, s = self.config.pi05, self.config.sensors
        n_prefix = len(p.image_keys) * p.num_image_tokens + p.max_token_len
        return (
            jnp.zeros((batch, n_prefix, p.paligemma.width), jnp.float32),
            jnp.ones((batch, n_prefix), jnp.bool_),
            jnp.zeros((batch, s.ft_channels), jnp.float32),
        )

    @batched_init
    def init_head(self, rng: jax.Array) -> Params:
        return self.head.init(rng, *self._example())["params"]

    def output_hook_factory(self, params: Params, sensors: Any, sink: dict[str, Any] | None):
        head, horizon = self.head, self.config.pi05.action_horizon

        def factory(prefix: Prefix, prefix_out: jax.Array):
            t = prefix_out.shape[1] + 1
            if t < horizon:
                raise ValueError(f"forcevla: prefix tokens + force token = {t} < action horizon {horizon}; "
                                 "ForceVLA adds the last S head tokens to the S action tokens")
            def forcevla_head(head_params, prefix_out, prefix_mask, ft_history, history_mask):
                ft_now = last_observed(ft_history, history_mask)
                return head.apply({"params": head_params}, prefix_out, prefix_mask, ft_now)

            # A named nested jit, so a traced program shows each evaluation of the head as one call site.
            y, stats = jax.jit(forcevla_head)(
                params[NAME], prefix_out, prefix.input_mask, sensors.ft_history, sensors.history_mask
            )
            record(sink, f"{NAME}/moe", {"expert_load": stats.expert_load, "dropped_fraction": stats.dropped_fraction,
                                          "router_entropy": stats.router_entropy,
                                          "load_balance_loss": stats.load_balance_loss, "router_z_loss": stats.router_z_loss})
            add = y[:, -horizon:]

            def hook(suffix_out: jax.Array) -> jax.Array:
                return (suffix_out.astype(jnp.float32) + add).astype(suffix_out.dtype)

            return hook

        return factory


def forcevla_config(pi05: Pi05Config, sensors: SensorSpec, **head: Any) -> ForceVLAConfig:
    return ForceVLAConfig(pi05=pi05, sensors=sensors, head=FVLMoEConfig(**head))
