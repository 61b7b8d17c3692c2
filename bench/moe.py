"""Top-2-of-4 MoE cost vs evaluating all four experts densely, and PSR encoder step times.

    python bench/moe.py                         # width 512, capacity factor 1.0, tiny + mid step times
                                                # (plus the FLOPs ratio at the preset capacity factor 1.25)
    python bench/moe.py --width 1536 --out moe.json
    python bench/moe.py --skip-steps            # FLOPs only

FLOPs come from XLA's cost analysis of the compiled functions (`jax.jit(f).lower(...).compile()
.cost_analysis()["flops"]`), forward pass, on the same router and expert parameters:
  * top2:  `psr_jax.moe.MoEFeedForward` (float32 router, GShard capacity, gather dispatch, gather combine)
  * dense: the same router and gates, but every expert evaluated on every token and the outputs combined
           with the (zero outside the top-2) gates, i.e. what an einsum-over-all-experts layer costs.
Ratio = top2 / dense; with capacity factor c the expert matmuls shrink to ~ 2c/4 of dense.

Step times: median wall time of a jitted Stage-1 step (value_and_grad of Eq. (1) through encoder and
decoder) and of the encoder forward alone, on synthetic inputs, after one warm-up call, for the `tiny`
and `mid` presets.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from psr_jax import losses
from psr_jax.config import MoEConfig, get_config
from psr_jax.decoder import PredictionDecoder
from psr_jax.encoder import PSREncoder
from psr_jax.moe import MoEFeedForward, expert_ffn, route
from psr_jax.params import encoder_input_specs


def compiled_flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, list | tuple):  # older jax returned one dict per computation
        cost = cost[0]
    return float(cost["flops"])


def dense_all_experts(params: dict[str, Any], x: jax.Array, mask: jax.Array, top_k: int) -> jax.Array:
    """Every expert on every token, combined with the top-k gates (zeros elsewhere)."""
    p = params["params"]
    e = p["router"].shape[-1]
    logits = jnp.einsum("gsd,de->gse", x.astype(jnp.float32), p["router"])
    routing = route(logits, mask, top_k, capacity=x.shape[1])
    weights = jnp.sum(jax.nn.one_hot(routing.expert_index, e) * routing.gate[..., None], axis=2)  # [g,s,e]
    weights = weights * mask[..., None]
    # all tokens into every expert: buffers [g, e, s, d]
    buffers = jnp.broadcast_to(x[:, None], (x.shape[0], e, *x.shape[1:]))
    y = expert_ffn(buffers, p["gate"], p["up"], p["down"])  # [g,e,s,d]
    return jnp.einsum("gesd,gse->gsd", y, weights.astype(y.dtype))


def moe_flops(width: int, mlp_ratio: int, groups: int, tokens: int, capacity_factor: float) -> dict[str, float]:
    layer = MoEFeedForward(num_experts=4, top_k=2, hidden=mlp_ratio * width, capacity_factor=capacity_factor)
    x = jax.random.normal(jax.random.key(0), (groups, tokens, width))
    mask = jnp.ones((groups, tokens), bool)
    params = jax.jit(layer.init)(jax.random.key(1), x, mask)
    top2 = compiled_flops(lambda p, x, m: layer.apply(p, x, m)[0], params, x, mask)
    dense = compiled_flops(lambda p, x, m: dense_all_experts(p, x, m, 2), params, x, mask)
    # sanity: with ample capacity, both compute the same function
    wide = MoEFeedForward(num_experts=4, top_k=2, hidden=mlp_ratio * width, capacity_factor=4.0)
    y_sparse = jax.jit(lambda p, x, m: wide.apply(p, x, m)[0])(params, x, mask)
    y_dense = jax.jit(lambda p, x, m: dense_all_experts(p, x, m, 2))(params, x, mask)
    max_diff = float(jnp.max(jnp.abs(y_sparse - y_dense)))
    return {
        "width": width,
        "hidden": mlp_ratio * width,
        "groups": groups,
        "tokens_per_group": tokens,
        "capacity_factor": capacity_factor,
        "flops_top2": top2,
        "flops_dense_all_experts": dense,
        "ratio": top2 / dense,
        "max_abs_diff_ample_capacity_vs_dense": max_diff,
    }


def step_time(preset: str, batch: int, repeats: int) -> dict[str, float]:
    cfg = get_config(preset)
    enc, dec = PSREncoder(cfg), PredictionDecoder(cfg)
    rng = np.random.default_rng(0)
    inputs = [
        jnp.ones(s.shape, bool) if s.dtype == jnp.bool_ else jnp.asarray(rng.normal(size=s.shape), s.dtype)
        for s in encoder_input_specs(cfg, batch)
    ]
    p, a = cfg.horizon, cfg.action_dim
    targets = {
        "future_ft": jnp.asarray(rng.normal(size=(batch, p, cfg.ft_channels)), jnp.float32),
        "future_effort": jnp.asarray(rng.normal(size=(batch, p, cfg.effort_channels)), jnp.float32),
        "future_mask": jnp.ones((batch, p), bool),
        "displacement": jnp.asarray(rng.normal(size=(batch, a)), jnp.float32),
        "displacement_mask": jnp.ones((batch, a), bool),
    }

    def init(key):
        ep = enc.init(key, *inputs)
        z = jnp.zeros((cfg.num_layers, batch, cfg.num_tokens, cfg.width), cfg.compute_dtype)
        return {"encoder": ep, "decoder": dec.init(key, z, jnp.ones((batch, cfg.num_tokens), bool))}

    def loss(params):
        out = enc.apply(params["encoder"], *inputs)
        pred = dec.apply(params["decoder"], out.z, out.z_mask)
        return losses.stage1_loss(pred, targets, out.route_loss, cfg)[0]

    def median_time(fn, arg) -> float:
        jax.block_until_ready(fn(arg))
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn(arg))
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    params = jax.jit(init)(jax.random.key(0))
    t0 = time.perf_counter()
    step = jax.jit(jax.value_and_grad(loss)).lower(params).compile()
    compile_s = time.perf_counter() - t0
    encode = jax.jit(lambda ep: enc.apply(ep, *inputs).z)
    return {
        "batch": batch,
        "compile_s": compile_s,
        "step_s_median": median_time(step, params),
        "encoder_forward_s_median": median_time(encode, params["encoder"]),
        "repeats": repeats,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--width", type=int, default=512, help="model width of the MoE layer (>= 512 is realistic)")
    ap.add_argument("--mlp-ratio", type=int, default=4)
    ap.add_argument("--groups", type=int, default=8, help="routing groups (examples)")
    ap.add_argument("--tokens", type=int, default=256, help="tokens per routing group")
    ap.add_argument("--capacity-factor", type=float, default=1.0)
    ap.add_argument("--skip-steps", action="store_true", help="only measure FLOPs")
    ap.add_argument("--tiny-batch", type=int, default=8)
    ap.add_argument("--mid-batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args()

    moe = moe_flops(args.width, args.mlp_ratio, args.groups, args.tokens, args.capacity_factor)
    print(
        f"MoE top-2 of 4, width {moe['width']}, hidden {moe['hidden']}, {args.groups}x{args.tokens} tokens, "
        f"capacity factor {args.capacity_factor}: top2 {moe['flops_top2']:.4g} FLOPs vs dense all-4 "
        f"{moe['flops_dense_all_experts']:.4g} -> ratio {moe['ratio']:.3f} "
        f"(ample-capacity output diff vs dense {moe['max_abs_diff_ample_capacity_vs_dense']:.2e})"
    )
    # Also at the preset's capacity factor (MoEConfig: 1.25, Switch's training default), the one the
    # encoder actually runs with.
    preset_cf = MoEConfig().capacity_factor
    moe_preset = moe if preset_cf == args.capacity_factor else moe_flops(args.width, args.mlp_ratio, args.groups,
                                                                          args.tokens, preset_cf)
    print(f"  at the preset's capacity factor {preset_cf}: ratio {moe_preset['ratio']:.3f}")
    result: dict[str, Any] = {
        "flops_ratio_top2_vs_dense": moe["ratio"],
        "flops_ratio_top2_vs_dense_preset_cf": moe_preset["ratio"],
        "moe": moe,
        "moe_preset_cf": moe_preset,
        "device": str(jax.devices()[0].device_kind),
        "platform": platform.platform(),
        "jax": jax.__version__,
    }
    if not args.skip_steps:
        steps = {
            "tiny": step_time("tiny", args.tiny_batch, args.repeats),
            "mid": step_time("mid", args.mid_batch, args.repeats),
        }
        for name, s in steps.items():
            print(f"Stage-1 step ({name}, batch {s['batch']}): {s['step_s_median'] * 1e3:.1f} ms median "
                  f"of {s['repeats']} (compile {s['compile_s']:.1f} s); encoder forward "
                  f"{s['encoder_forward_s_median'] * 1e3:.1f} ms")  # fmt: skip
        result["encoder_step_times"] = steps
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
