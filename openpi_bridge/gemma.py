"""The Gemma mixture of pi0.5: PaliGemma and the action expert as two token groups sharing one attention.

Each token group ("expert") has its own projections, norms and MLP; at every layer the groups'
queries, keys and values are concatenated along the sequence and attend jointly under one mask. Group 0
(PaliGemma) uses plain RMSNorm; group 1 (the action expert) uses adaRMS conditioned on the flow time,
whose gate scales each sublayer's residual. Parameters are openpi's pure dict, path for path: layer
weights stacked on a leading depth axis under `layers/`, group 1's names carrying the `_1` suffix (so
PaliGemma's own weights load unchanged).

The depth loop is a `jax.lax.scan` over the stacked weights. The expert hook (ARCHITECTURE.md,
contracts 1-3) splits it into contiguous segments [0, d_1], (d_1, d_2], ... of the same stacked
arrays and calls the hook on the action-expert tokens between segments, so no layer is unrolled or
computed twice and the parameter layout does not change. Each segment is its own scan, so XLA compiles
the layer once per segment (and once more per segment for its gradient): with a hook after every layer
that is the unrolled program's compile time. A `ScannedHook` (one that takes a traced site index) avoids
it: the whole depth stays one scan and the hook runs inside its body after each layer whose per-layer
site index is >= 0 (a `lax.cond`, so layers without a site compute nothing extra), i.e. the layer and the
hook are each compiled once.

Einsum legend (openpi / big_vision):
    L  layer (depth)          B  batch
    T  query tokens           S  key/value tokens
    N  query heads            K  key/value heads        G  query heads per key/value head
    H  head dim               D  group width (d_model)  F  MLP hidden size
    C  adaRMS condition width
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from openpi_bridge.config import GemmaConfig

# A masked logit: openpi's (and Gemma's) constant, slightly above float32's minimum so the softmax of a
# fully masked row stays finite.
MASKED_LOGIT = -2.3819763e38
RMS_EPS = 1e-6
ROPE_MAX_WAVELENGTH = 10_000

Params = dict[str, Any]
KVCache = tuple[Float[Array, "L B S K H"], Float[Array, "L B S K H"]]
# expert_hook(site_index j, action-expert tokens (B, S, D)) -> same shape and dtype.
ExpertHook = Callable[[int, Array], Array]


@dataclasses.dataclass(frozen=True)
class ScannedHook:
    """An expert hook whose site index may be a traced int32 scalar (it indexes stacked per-site arrays),
    so `GemmaMixture` can call it inside the one scan over all layers instead of splitting the scan."""

    fn: Callable[[Array, Array], Array]

    def __call__(self, j: int | Array, h: Array) -> Array:
        return self.fn(j, h)


# Parameter names that exist once per token group (`group_name` gives group i's copy).
GROUPED_NAMES: tuple[str, ...] = (
    "q_einsum",
    "kv_einsum",
    "qkv_einsum",
    "attn_vec_einsum",
    "mlp",
    "pre_attention_norm",
    "pre_ffw_norm",
    "final_norm",
)


def group_name(name: str, group: int) -> str:
    """openpi's naming: group 0 has no suffix (PaliGemma weights load as they are), group i gets `_i`."""
    return name if group == 0 else f"{name}_{group}"


def split_groups(llm_params: Params, num_groups: int) -> list[Params]:
    """Split an `llm` parameter tree into one subtree per token group (the embedder goes to group 0)."""
    names = {group_name(n, g): g for g in range(num_groups) for n in GROUPED_NAMES}

    def walk(tree: Params, group: int | None) -> list[Params]:
        out: list[Params] = [{} for _ in range(num_groups)]
        for key, value in tree.items():
            g = names.get(key, group)
            if isinstance(value, dict):
                for i, sub in enumerate(walk(value, g)):
                    if sub:
                        out[i][key] = sub
            else:
                out[0 if g is None else g][key] = value
        return out

    return walk(llm_params, None)


def rms_norm(
    params: Params, x: Float[Array, "B T D"], cond: Float[Array, "B C"] | None
) -> tuple[Float[Array, "B T D"], Float[Array, "B 1 D"] | None]:
    """RMSNorm (variance in float32), plain `* (1 + scale)` or adaptive with (scale, shift, gate).

    Returns the normed tokens in x's dtype and the residual gate (None for a plain norm).
    """
    dtype = x.dtype
    var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
    normed = x * jnp.reciprocal(jnp.sqrt(var + RMS_EPS))  # float32
    if cond is None:
        return (normed * (1 + params["scale"])).astype(dtype), None
    dense = params["Dense_0"]
    # flax Dense(dtype=x.dtype): input and weights cast to the activation dtype before the matmul.
    modulation = jnp.dot(cond.astype(dtype), dense["kernel"].astype(dtype)) + dense["bias"].astype(dtype)
    scale, shift, gate = jnp.split(modulation[:, None, :], 3, axis=-1)
    return (normed * (1 + scale) + shift).astype(dtype), gate


def apply_rope(x: Float[Array, "B T N H"], positions: Int[Array, "B T"]) -> Float[Array, "B T N H"]:
    """Rotary position embedding, halves convention (first half pairs with second half), in float32."""
    half = x.shape[-1] // 2
    freq_exponents = (2.0 / x.shape[-1]) * jnp.arange(half, dtype=jnp.float32)
    timescale = ROPE_MAX_WAVELENGTH**freq_exponents
    numerator = positions[..., None].astype(jnp.float32)  # B T 1
    # A true float32 division, as openpi's compiled graph computes it. Current XLA rewrites a division
    # by a broadcast into a multiplication by the reciprocal, which moves angles ~1e3 by an ulp (4e-5
    # in k); materialising the broadcast divisor behind a barrier keeps the exact division.
    divisor = jax.lax.optimization_barrier(jnp.broadcast_to(timescale, (*positions.shape, half)))
    radians = (numerator / divisor)[..., None, :]  # B T 1 H/2
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def _attention_core(
    q: Float[Array, "B K G T H"], k: Float[Array, "B K S H"], v: Float[Array, "B K S H"], mask: Bool[Array, "B T S"], dtype
) -> Float[Array, "B K G T H"]:
    """softmax(q k^T, masked) v: logits and softmax in float32, the result in `dtype`."""
    logits = jnp.einsum("BKGTH,BKSH->BKGTS", q, k, preferred_element_type=jnp.float32)
    masked = jnp.where(mask[:, None, None, :, :], logits, MASKED_LOGIT)
    probs = jax.nn.softmax(masked, axis=-1).astype(dtype)
    return jnp.einsum("BKGTS,BKSH->BKGTH", probs, v)


def _residual(x, y, gate):
    return x + y if gate is None else x + y * gate


def feed_forward(params: Params, x: Float[Array, "B T D"]) -> Float[Array, "B T D"]:
    """Gated GELU (tanh approximation): (gelu(x W_gate) * x W_up) W_down."""
    dtype = x.dtype
    w_gating = params["gating_einsum"].astype(dtype)  # 2 D F
    gate = nn.gelu(jnp.dot(x, w_gating[0]))
    hidden = gate * jnp.dot(x, w_gating[1])
    return jnp.dot(hidden, params["linear"].astype(dtype))


@dataclasses.dataclass(frozen=True)
class GemmaMixture:
    """The mixture transformer. Stateless: every method takes the `llm` parameter dict.

    `adarms_cond_dims[i]` is the width of group i's adaRMS condition, or None for plain RMSNorm
    (pi0.5: (None, action_expert.width)).
    """

    configs: tuple[GemmaConfig, ...]
    adarms_cond_dims: tuple[int | None, ...]
    vocab_size: int
    embed_dtype: str = "float32"  # activation dtype
    remat: bool = True  # recompute each layer in the backward pass (openpi: nothing_saveable)
    # On CPU, an attention whose float32 logits over the whole batch would exceed this many bytes runs
    # over the batch in chunks of examples (`lax.map`) whose logits fit: the same products, but XLA on
    # CPU gives a batched attention's logits (and its fused softmax-matmul's scratch) fresh memory on every
    # call, and past a few tens of MB the page faults make a batch of B cost more than B single calls.
    # None (the default): always the whole batch in one call, as openpi.
    cpu_attention_chunk_bytes: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "configs", tuple(self.configs))
        object.__setattr__(self, "adarms_cond_dims", tuple(self.adarms_cond_dims))
        if len(self.adarms_cond_dims) != len(self.configs):
            raise ValueError(f"adarms_cond_dims has {len(self.adarms_cond_dims)} entries for {len(self.configs)} groups")
        first = self.configs[0]
        for c in self.configs[1:]:
            for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
                if getattr(c, field) != getattr(first, field):
                    raise ValueError(f"all token groups must share {field}: {[getattr(x, field) for x in self.configs]}")

    @property
    def depth(self) -> int:
        return self.configs[0].depth

    @property
    def expert_group(self) -> int:
        """The group the hook touches: the last one (the action expert)."""
        return len(self.configs) - 1

    # ---------------------------------------------------------------------------------------------
    # Parameters

    def init(self, rng: jax.Array, param_dtype: Any = jnp.float32) -> Params:
        """Fresh parameters with openpi's initializers (norm scales and adaRMS modulation start at zero).

        Each stacked weight is drawn in one call with the depth axis as an extra batch axis of its
        lecun-normal initializer (fans exclude it), so layers are independent draws of openpi's
        per-layer distribution. (The random stream differs from openpi's `nn.scan` init.)
        """
        depth = self.depth
        keys = iter(jax.random.split(rng, 8 * len(self.configs) + 1))

        def lecun(shape, in_axis, batch_axis=()):
            # Per-layer shape `shape`; axis 0 of the drawn array is depth, a batch axis.
            batch = (0, *(a + 1 for a in batch_axis))
            init = nn.initializers.lecun_normal(in_axis=in_axis, out_axis=-1, batch_axis=batch)
            return init(next(keys), (depth, *shape), param_dtype)

        def zeros(*shape):
            return jnp.zeros(shape, param_dtype)

        layers: Params = {"attn": {}}
        final: Params = {}
        for i, c in enumerate(self.configs):
            attn = layers["attn"]
            if c.num_kv_heads == c.num_heads:
                attn[group_name("qkv_einsum", i)] = {"w": lecun((3, c.num_heads, c.width, c.head_dim), -2, (0, 1))}
            else:
                attn[group_name("q_einsum", i)] = {"w": lecun((c.num_heads, c.width, c.head_dim), -2, (0,))}
                attn[group_name("kv_einsum", i)] = {"w": lecun((2, c.num_kv_heads, c.width, c.head_dim), -2, (0, 1))}
            attn[group_name("attn_vec_einsum", i)] = {"w": lecun((c.num_heads, c.head_dim, c.width), (-3, -2))}
            layers[group_name("mlp", i)] = {
                "gating_einsum": lecun((2, c.width, c.mlp_dim), -2, (0,)),
                "linear": lecun((c.mlp_dim, c.width), -2),
            }
            cond_dim = self.adarms_cond_dims[i]
            if cond_dim is None:
                for norm in ("pre_attention_norm", "pre_ffw_norm"):
                    layers[group_name(norm, i)] = {"scale": zeros(depth, c.width)}
                final[group_name("final_norm", i)] = {"scale": zeros(c.width)}
            else:
                for norm in ("pre_attention_norm", "pre_ffw_norm"):
                    layers[group_name(norm, i)] = {
                        "Dense_0": {"kernel": zeros(depth, cond_dim, 3 * c.width), "bias": zeros(depth, 3 * c.width)}
                    }
                final[group_name("final_norm", i)] = {
                    "Dense_0": {"kernel": zeros(cond_dim, 3 * c.width), "bias": zeros(3 * c.width)}
                }
        embedding = nn.initializers.normal()(next(keys), (self.vocab_size, self.configs[0].width), param_dtype)
        return {"embedder": {"input_embedding": embedding}, "layers": layers, **final}

    # ---------------------------------------------------------------------------------------------
    # Compute

    def embed(self, params: Params, tokens: Int[Array, "B T"]) -> Float[Array, "B T D"]:
        """Token embedding of group 0, scaled by sqrt(width) as Gemma does."""
        table = params["embedder"]["input_embedding"]
        x = table[(tokens,)]
        x = x * jnp.sqrt(self.configs[0].width).astype(x.dtype)
        return x.astype(self.embed_dtype)

    def _attention(self, lp: Params, xs, positions, mask, kv_cache):
        """One shared attention over the present groups; returns per-group outputs and this layer's k, v."""
        cfg0 = self.configs[0]
        dtype = next(x.dtype for x in xs if x is not None)
        qs, ks, vs = [], [], []
        for i, (x, c) in enumerate(zip(xs, self.configs, strict=True)):
            if x is None:
                continue
            attn = lp["attn"]
            if c.num_kv_heads == c.num_heads:
                q, k, v = jnp.einsum("BSD,3KDH->3BSKH", x, attn[group_name("qkv_einsum", i)]["w"].astype(dtype))
            else:
                q = jnp.einsum("BTD,NDH->BTNH", x, attn[group_name("q_einsum", i)]["w"].astype(dtype))
                k, v = jnp.einsum("BSD,2KDH->2BSKH", x, attn[group_name("kv_einsum", i)]["w"].astype(dtype))
            qs.append(q)
            ks.append(k)
            vs.append(v)
        q, k, v = (jnp.concatenate(y, axis=1) for y in (qs, ks, vs))

        q = apply_rope(q, positions)
        q = q * cfg0.head_dim**-0.5  # scaled after RoPE, in the activation dtype
        k = apply_rope(k, positions)
        new_kv = (k, v)  # this layer's cache entry: k after RoPE, v

        if kv_cache is not None:
            cache_k, cache_v = kv_cache
            k = jnp.concatenate([cache_k.astype(dtype), k], axis=1)
            v = jnp.concatenate([cache_v.astype(dtype), v], axis=1)

        b, t, n, h = q.shape
        # Heads are moved in front of the tokens before the two attention matmuls: the same products
        # as openpi's "BTKGH,BSKH->BKGTS", but XLA on CPU runs these batch-leading layouts faster.
        q = q.reshape(b, t, cfg0.num_kv_heads, n // cfg0.num_kv_heads, h).transpose(0, 2, 3, 1, 4)  # B K G T H
        k, v = k.transpose(0, 2, 1, 3), v.transpose(0, 2, 1, 3)  # B K S H
        rows = self._attention_rows(b, n * t * k.shape[2])
        if rows < b:
            encoded = jax.lax.platform_dependent(
                q, k, v, mask,
                cpu=lambda *a: jax.lax.map(lambda r: _attention_core(*(x[None] for x in r), dtype)[0], a, batch_size=rows),
                default=lambda *a: _attention_core(*a, dtype),
            )
        else:
            encoded = _attention_core(q, k, v, mask, dtype)
        encoded = encoded.transpose(0, 3, 1, 2, 4).reshape(b, t, n, h)  # B T N H

        outs, start = [], 0
        for i, x in enumerate(xs):
            if x is None:
                outs.append(None)
                continue
            end = start + x.shape[1]
            w = lp["attn"][group_name("attn_vec_einsum", i)]["w"].astype(dtype)
            outs.append(jnp.einsum("BTNH,NHD->BTD", encoded[:, start:end], w))
            start = end
        return outs, new_kv

    def _attention_rows(self, batch: int, logits_per_example: int) -> int:
        """Examples per attention call on CPU: the whole batch, or as many as fit the chunk budget."""
        budget = self.cpu_attention_chunk_bytes
        if budget is None or batch * logits_per_example * 4 <= budget:
            return batch
        return max(1, budget // (logits_per_example * 4))

    def _layer(self, lp: Params, xs, kv_cache, positions, mask, conds):
        """One transformer block: pre-norm attention and pre-norm MLP, each with a (gated) residual."""
        normed, gates = [], []
        for i, x in enumerate(xs):
            if x is None:
                normed.append(None)
                gates.append(None)
                continue
            y, g = rms_norm(lp[group_name("pre_attention_norm", i)], x, conds[i])
            normed.append(y)
            gates.append(g)
        attn_out, new_kv = self._attention(lp, normed, positions, mask, kv_cache)
        xs = [None if x is None else _residual(x, y, g) for x, y, g in zip(xs, attn_out, gates, strict=True)]

        out = []
        for i, x in enumerate(xs):
            if x is None:
                out.append(None)
                continue
            y, g = rms_norm(lp[group_name("pre_ffw_norm", i)], x, conds[i])
            out.append(_residual(x, feed_forward(lp[group_name("mlp", i)], y), g))
        return tuple(out), new_kv

    def _scan(self, layer_params: Params, xs, kv_cache, positions, mask, conds, hook=None):
        """Run a contiguous stack of layers (leading axis of `layer_params`) with `lax.scan`. `hook`:
        (ScannedHook, hook_layers), applied to the expert's tokens after each of those layers: under a
        `lax.cond` on the layer's site index, or unconditionally when every layer has a site."""
        site_list = None if hook is None else self._site_of_layer(hook[1])
        every_layer = site_list is not None and min(site_list) >= 0
        sites = None if site_list is None else jnp.asarray(site_list, jnp.int32)

        def body(carry, per_layer):
            lp, kv, site = per_layer
            carry, new_kv = self._layer(lp, carry, kv, positions, mask, conds)
            if site is not None:
                g = self.expert_group

                def site_hook(h):
                    return self._run_hook(hook[0], jnp.maximum(site, 0), (None,) * g + (h,))[g]

                h = site_hook(carry[g]) if every_layer else jax.lax.cond(site >= 0, site_hook, lambda h: h, carry[g])
                carry = tuple(h if i == g else x for i, x in enumerate(carry))
            return carry, new_kv

        if self.remat:
            body = jax.checkpoint(body, prevent_cse=False, policy=jax.checkpoint_policies.nothing_saveable)
        return jax.lax.scan(body, xs, (layer_params, kv_cache, sites))

    def __call__(
        self,
        params: Params,
        xs: Sequence[Float[Array, "B _T _D"] | None],
        positions: Int[Array, "B T"],
        mask: Bool[Array, "B T S"],
        adarms_cond: Sequence[Float[Array, "B C"] | None] | None = None,
        *,
        kv_cache: KVCache | None = None,
        expert_hook: ExpertHook | None = None,
        hook_layers: tuple[int, ...] = (),
    ) -> tuple[list[Float[Array, "B _T _D"] | None], KVCache]:
        """Forward the present token groups (None = group absent) through every layer and the final norms.

        Three uses: the joint prefix+suffix pass (training), the prefix-only pass whose returned
        (k, v) is the KV cache, and the suffix-only pass given the prefix `kv_cache` (keys/values of
        the cached tokens are prepended at every layer). The returned (k, v) are those of the tokens in
        `xs` only, stacked over layers: (L, B, T, K, H), k after RoPE.

        `expert_hook(j, h)` runs on the action-expert tokens right after layer `hook_layers[j]`
        (0-indexed, strictly increasing) and returns tokens of the same shape; it is skipped when the
        action expert is absent (the prefix-only pass).
        """
        xs = tuple(xs)
        if len(xs) != len(self.configs):
            raise ValueError(f"expected {len(self.configs)} token groups, got {len(xs)}")
        if all(x is None for x in xs):
            raise ValueError("at least one token group must be present")
        dtype = jnp.dtype(self.embed_dtype)
        xs = tuple(None if x is None else x.astype(dtype) for x in xs)
        total = sum(x.shape[1] for x in xs if x is not None)
        batch = next(x.shape[0] for x in xs if x is not None)
        cached = 0 if kv_cache is None else kv_cache[0].shape[2]
        if positions.shape != (batch, total):
            raise ValueError(f"positions: expected shape {(batch, total)}, got {positions.shape}")
        if mask.shape != (batch, total, cached + total):
            raise ValueError(f"attention mask: expected shape {(batch, total, cached + total)}, got {mask.shape}")
        conds = tuple(adarms_cond) if adarms_cond is not None else (None,) * len(self.configs)
        for i, (c, dim) in enumerate(zip(conds, self.adarms_cond_dims, strict=True)):
            if xs[i] is not None and (c is None) != (dim is None):
                raise ValueError(f"group {i}: adaRMS condition {'missing' if dim else 'given to a plain-RMSNorm group'}")
            if c is not None and c.shape != (batch, dim):
                raise ValueError(f"adarms_cond[{i}]: expected shape {(batch, dim)}, got {c.shape}")

        layer_params = params["layers"]
        hooked = expert_hook is not None and xs[self.expert_group] is not None
        if hooked and isinstance(expert_hook, ScannedHook):
            xs, new_kv = self._scan(layer_params, xs, kv_cache, positions, mask, conds,
                                    hook=(expert_hook, hook_layers))
            return self._final_norms(params, xs, conds), new_kv
        segments = self._segments(hook_layers) if hooked else [(0, self.depth)]
        kvs_k, kvs_v = [], []
        for j, (lo, hi) in enumerate(segments):
            if hi > lo:
                seg = jax.tree.map(lambda p, lo=lo, hi=hi: p[lo:hi], layer_params)
                seg_cache = None if kv_cache is None else (kv_cache[0][lo:hi], kv_cache[1][lo:hi])
                xs, (k, v) = self._scan(seg, xs, seg_cache, positions, mask, conds)
                kvs_k.append(k)
                kvs_v.append(v)
            if j < len(segments) - 1:  # a hook site follows this segment
                xs = self._run_hook(expert_hook, j, xs)
        new_kv = (jnp.concatenate(kvs_k, axis=0), jnp.concatenate(kvs_v, axis=0))
        return self._final_norms(params, xs, conds), new_kv

    def _final_norms(self, params: Params, xs, conds) -> list:
        outs = []
        for i, x in enumerate(xs):
            if x is None:
                outs.append(None)
                continue
            name = group_name("final_norm", i)
            outs.append(rms_norm(params[name], x, conds[i])[0])
        return outs

    def _segments(self, hook_layers: tuple[int, ...]) -> list[tuple[int, int]]:
        """[0, d1+1), [d1+1, d2+1), ..., [dn+1, depth): one segment per hook site plus the remainder."""
        layers = tuple(int(d) for d in hook_layers)
        if not layers:
            raise ValueError("expert_hook given with empty hook_layers")
        if any(b <= a for a, b in zip(layers, layers[1:], strict=False)) or layers[0] < 0 or layers[-1] >= self.depth:
            raise ValueError(f"hook_layers must be strictly increasing in [0, {self.depth - 1}], got {layers}")
        bounds = [0, *(d + 1 for d in layers), self.depth]
        return list(zip(bounds[:-1], bounds[1:], strict=True))

    def _site_of_layer(self, hook_layers: tuple[int, ...]) -> list[int]:
        """The hook site j that follows each layer, -1 where none (hook_layers validated as above)."""
        self._segments(hook_layers)
        site = [-1] * self.depth
        for j, layer in enumerate(hook_layers):
            site[int(layer)] = j
        return site

    def _run_hook(self, expert_hook: ExpertHook, j: int, xs):
        g = self.expert_group
        h = xs[g]
        out = expert_hook(j, h)
        if out.shape != h.shape or out.dtype != h.dtype:
            raise ValueError(
                f"expert_hook at site {j if isinstance(j, int) else '(scanned)'} returned {out.shape} {out.dtype}; expected the input's {h.shape} {h.dtype}"
            )
        return tuple(out if i == g else x for i, x in enumerate(xs))
