"""ForceVLA2-pi0.5: the paper's adapted ForceVLA2 short-horizon force-conditioning pathway.

The paper (Experimental Setup, "Baselines") keeps three parts of ForceVLA2 and drops its force prompting,
progress-transition supervision and hybrid force-position controller: "cross-modal physical-state
interaction, direct F/T bypass, and token-wise Top-1 three-expert Cross-Scale MoE". ForceVLA2 has no
public code; this is our reading, part by part (docs/baselines.md gives the reasons):

  (a) physical-state tokens   u_tau = embed([F/T_tau ; q_tau * joint_mask ; effort_tau]) + frame_tau,
                               one token per history frame tau (masked frames stay masked)
  (b) cross-modal physical-state interaction
                               u = u + CA(norm(u), norm(prefix_out))      the physical state queries the
                               u = u + FFN(norm(u))                        VLM's (PaliGemma's) prefix output
  (c) cross scales            c_k = masked mean of u over the last w_k frames, w = `scales`
                               (default: the current frame, the last third, the whole history)
  (d) token-wise Top-1 three-expert Cross-Scale MoE, per action token i of the action expert's output:
                               x_i = norm(suffix_out_i);  p_i = softmax(x_i R);  k* = argmax p_i
                               y_i = p_i[k*] * FFN_k*(x_i + c_k* V_k*)     expert k reads scale k
  (e) direct F/T bypass        b = F/T_now U                              straight to the action stream
      suffix_out' = suffix_out + y + b  ->  action_out_proj

(a)-(c) and (e)'s projection of the current F/T depend only on the request, so they are computed once
per request (before the flow loop); only (d) runs at every flow step (it reads the action tokens).
Identity at init: the experts' down projections and U start at zero, so a fresh ForceVLA2 is pi0.5.
Routing: one group per example (the S action tokens), no capacity limit (three experts on S tokens are
computed densely and the top-1 output is selected), Switch gates (the raw top-1 probability, so the
router learns from the task loss) and the Switch load-balance + router z-loss added with weight 0.01.

Einsum legend:
    B batch    h history frames    P prefix tokens    S action tokens    k scales = experts (3)
    D pathway width    W PaliGemma width    E action-expert width    f expert hidden    C sensor channels
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import flax.linen as nn
import jax
import jax.numpy as jnp

from openpi_bridge.batched_random import batched_init
from openpi_bridge.config import Pi05Config
from openpi_bridge.pi05 import Prefix
from psr_jax import moe
from psr_jax.history import last_observed
from psr_jax.layers import Attention, FeedForward, RMSNorm, dense_init
from psr_jax.methods.base import OutputHeadMethod, Params, SensorSpec, record

NAME = "forcevla2"


@dataclasses.dataclass(frozen=True)
class CrossScaleConfig:
    """The adapted pathway. Paper: Top-1, three experts, token-wise; everything else is our choice."""

    num_experts: int = 3  # paper: "three-expert Cross-Scale MoE" (one expert per scale)
    top_k: int = 1  # paper: "token-wise Top-1"
    width: int | None = None  # our choice: D = the action-expert width (None)
    num_heads: int | None = None  # our choice: the action expert's head count (None)
    head_dim: int | None = None  # our choice: the action expert's head dim (None)
    expert_hidden: int | None = None  # our choice: the action expert's MLP width (None)
    # Our choice: the scales' windows in frames, newest last; None = (1, ceil(h / 3), h).
    scales: tuple[int, ...] | None = None
    route_loss_weight: float = 0.01  # our choice: Switch Transformer's load-balance weight

    def __post_init__(self):
        if self.top_k != 1:
            raise ValueError(f"forcevla2.top_k: the paper's Cross-Scale MoE is Top-1, got {self.top_k}")
        if self.scales is not None:
            object.__setattr__(self, "scales", tuple(int(w) for w in self.scales))  # JSON gives a list
        if self.scales is not None and len(self.scales) != self.num_experts:
            raise ValueError(f"forcevla2.scales: one window per expert ({self.num_experts}), got {self.scales}")


@dataclasses.dataclass(frozen=True)
class ForceVLA2Config:
    pi05: Pi05Config
    sensors: SensorSpec
    head: CrossScaleConfig = dataclasses.field(default_factory=CrossScaleConfig)

    def __post_init__(self):
        for w in self.scales:
            if not 1 <= w <= self.sensors.history:
                raise ValueError(f"forcevla2.scales: windows must be in [1, h={self.sensors.history}], got {self.scales}")

    @property
    def scales(self) -> tuple[int, ...]:
        h = self.sensors.history
        return self.head.scales if self.head.scales is not None else (1, math.ceil(h / 3), h)

    def replace(self, **changes: Any) -> ForceVLA2Config:
        return dataclasses.replace(self, **changes)


class PhysicalStateContext(nn.Module):
    """(a)-(c): sensor history x prefix output -> one context per scale [B, k, D] (once per request)."""

    width: int
    num_heads: int
    head_dim: int
    hidden: int
    scales: tuple[int, ...]

    @nn.compact
    def __call__(self, prefix_out, prefix_mask, ft, q, q_mask, effort, history_mask) -> jax.Array:
        b, h, _ = ft.shape
        frames = jnp.concatenate([ft, jnp.where(q_mask[:, None, :], q, 0.0), effort], axis=-1).astype(jnp.float32)
        u = nn.Dense(self.width, kernel_init=dense_init, name="state_embed")(frames)
        u = u + self.param("frame_embed", nn.initializers.normal(0.02), (h, self.width), jnp.float32)
        kv = RMSNorm(name="prefix_norm")(prefix_out.astype(jnp.float32))
        u = u + Attention(self.num_heads, self.head_dim, name="cross_attention")(RMSNorm(name="query_norm")(u), kv, prefix_mask)
        u = u + FeedForward(self.hidden, name="ffn")(RMSNorm(name="ffn_norm")(u))
        # (c) masked mean over the newest w frames of each scale.
        newest = jnp.arange(h)[None, :] >= (h - jnp.asarray(self.scales))[:, None]  # [k, h]
        weight = (newest[None] & history_mask[:, None, :]).astype(jnp.float32)  # [B, k, h]
        total = jnp.einsum("Bkh,BhD->BkD", weight, u)
        return total / jnp.maximum(jnp.sum(weight, axis=-1, keepdims=True), 1.0)


class CrossScaleMoE(nn.Module):
    """(d) + (e) at every flow step: Top-1 of three scale experts per action token, plus the F/T bypass."""

    num_experts: int
    hidden: int

    @nn.compact
    def __call__(self, suffix_out, context, bypass_in) -> tuple[jax.Array, moe.MoEStats, jax.Array]:
        b, s, e_w = suffix_out.shape
        k, f = self.num_experts, self.hidden
        x = RMSNorm(name="action_norm")(suffix_out.astype(jnp.float32))
        router = self.param("router", dense_init, (e_w, k), jnp.float32)
        logits = jnp.einsum("BSE,Ek->BSk", x, router)
        mask = jnp.ones((b, s), jnp.bool_)
        routing = moe.route(logits, mask, 1, s, renormalize=False)  # capacity s: no token is ever dropped
        ctx_proj = self.param("context_proj", nn.initializers.lecun_normal(in_axis=1, out_axis=2, batch_axis=(0,)),
                              (k, context.shape[-1], e_w), jnp.float32)
        expert_in = x[:, None] + jnp.einsum("BkD,kDE->BkE", context, ctx_proj)[:, :, None, :]  # [B, k, S, E]
        fan_in = nn.initializers.lecun_normal(in_axis=1, out_axis=2, batch_axis=(0,))
        w_gate = self.param("gate", fan_in, (k, e_w, f), jnp.float32)
        w_up = self.param("up", fan_in, (k, e_w, f), jnp.float32)
        w_down = self.param("down", nn.initializers.zeros, (k, f, e_w), jnp.float32)  # identity at init
        hid = nn.gelu(jnp.einsum("BkSE,kEf->BkSf", expert_in, w_gate)) * jnp.einsum("BkSE,kEf->BkSf", expert_in, w_up)
        y_all = jnp.einsum("BkSf,kfE->BkSE", hid, w_down)
        pick = jax.nn.one_hot(routing.expert_index[..., 0], k, dtype=jnp.float32) * routing.gate  # [B, S, k]
        y = jnp.einsum("BkSE,BSk->BSE", y_all, pick)
        bypass = self.param("bypass", nn.initializers.zeros, (bypass_in.shape[-1], e_w), jnp.float32)  # identity at init
        b_out = jnp.einsum("BC,CE->BE", bypass_in.astype(jnp.float32), bypass)
        return y + b_out[:, None, :], moe.moe_stats(logits, routing, mask), routing.expert_index[..., 0]


@dataclasses.dataclass(frozen=True)
class ForceVLA2(OutputHeadMethod):
    config: ForceVLA2Config
    remat: bool = True

    name: ClassVar[str] = NAME
    key: ClassVar[str | None] = NAME

    @property
    def route_loss_weight(self) -> float:  # type: ignore[override]
        return self.config.head.route_loss_weight

    def _dims(self) -> dict[str, int]:
        c, ex = self.config.head, self.config.pi05.action_expert
        return {
            "width": c.width or ex.width,
            "num_heads": c.num_heads or ex.num_heads,
            "head_dim": c.head_dim or ex.head_dim,
            "hidden": c.expert_hidden or ex.mlp_dim,
        }

    @property
    def context(self) -> PhysicalStateContext:
        d = self._dims()
        return PhysicalStateContext(d["width"], d["num_heads"], d["head_dim"], d["hidden"], self.config.scales)

    @property
    def moe_head(self) -> CrossScaleMoE:
        return CrossScaleMoE(self.config.head.num_experts, self._dims()["hidden"])

    @batched_init
    def init_head(self, rng: jax.Array) -> Params:
        p, s = self.config.pi05, self.config.sensors
        k_ctx, k_moe = jax.random.split(rng)
        n_prefix = len(p.image_keys) * p.num_image_tokens + p.max_token_len
        z = jnp.zeros
        ctx = self.context.init(
            k_ctx, z((1, n_prefix, p.paligemma.width)), jnp.ones((1, n_prefix), bool), z((1, s.history, s.ft_channels)),
            z((1, s.history, s.action_dim)), jnp.ones((1, s.action_dim), bool), z((1, s.history, s.effort_channels)),
            jnp.ones((1, s.history), bool),
        )["params"]
        head = self.moe_head.init(
            k_moe, z((1, p.action_horizon, p.action_expert.width)), z((1, len(self.config.scales), self._dims()["width"])),
            z((1, s.ft_channels)),
        )["params"]
        return {"physical_state": ctx, "cross_scale_moe": head}

    def output_hook_factory(self, params: Params, sensors: Any, sink: dict[str, Any] | None):
        context_mod, moe_mod = self.context, self.moe_head
        head_params = params[NAME]

        def factory(prefix: Prefix, prefix_out: jax.Array):
            def forcevla2_context(ctx_params, prefix_out, prefix_mask, sensors):
                context = context_mod.apply(
                    {"params": ctx_params}, prefix_out, prefix_mask, sensors.ft_history, sensors.joint_state_history,
                    sensors.joint_mask, sensors.joint_effort_history, sensors.history_mask,
                )
                return context, last_observed(sensors.ft_history, sensors.history_mask)

            # A named nested jit: once per request, outside the flow loop (the tests count its call sites).
            context, ft_now = jax.jit(forcevla2_context)(head_params["physical_state"], prefix_out, prefix.input_mask, sensors)

            def hook(suffix_out: jax.Array) -> jax.Array:
                delta, stats, _ = moe_mod.apply({"params": head_params["cross_scale_moe"]}, suffix_out, context, ft_now)
                if sink is not None:
                    sink["route_loss"] = stats.route_loss
                record(sink, f"{NAME}/moe", {"expert_load": stats.expert_load, "dropped_fraction": stats.dropped_fraction,
                                              "router_entropy": stats.router_entropy,
                                              "load_balance_loss": stats.load_balance_loss,
                                              "router_z_loss": stats.router_z_loss})
                return (suffix_out.astype(jnp.float32) + delta).astype(suffix_out.dtype)

            return hook

        return factory


def forcevla2_config(pi05: Pi05Config, sensors: SensorSpec, **head: Any) -> ForceVLA2Config:
    return ForceVLA2Config(pi05=pi05, sensors=sensors, head=CrossScaleConfig(**head))
