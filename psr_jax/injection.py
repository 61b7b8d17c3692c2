"""Multi-depth gated cross-attention from the PSR hierarchy into the action expert (paper Eq. (3)).

After action-expert layer d_j:  q_j = Norm(h~),  h <- h~ + sigma(eta_j) * CA_j(q_j, z_j, z_j),
applied to the action-expert tokens only. The output projection of every CA_j starts at zero, so a fresh
PSR-VLA computes exactly what pi0.5 computes (ARCHITECTURE.md contract 2), as openpi's adaRMS does.

Keys and values depend only on Z, never on the flow step, so `precompute` derives them once per request
and `apply_site` reuses them at every Euler step (paper Sec. III-D: "Z is computed once ... and reused").

Einsum legend:
    J  injection site            L  PSR level (z_1..z_6)
    B  batch                     S  action-expert tokens (queries)
    N  PSR tokens (keys)         D  PSR width
    W  action-expert width       H  heads          K  head dim
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Literal, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

Alignment = Literal["default", "shared_z6", "reversed", "output_level"]
ALIGNMENTS: tuple[str, ...] = ("default", "shared_z6", "reversed", "output_level")

# Large negative logit for masked keys; the same constant openpi uses for masked attention logits.
_MASKED_LOGIT = -2.3819763e38


@dataclasses.dataclass(frozen=True)
class InjectionConfig:
    """Where and how Z enters the action expert."""

    # Depth alignment (paper Q2/Q3 ablations):
    #   default      z_i after expert layer round(i * depth / L) (1-indexed); 3, 6, ..., 18 for depth 18.
    #   shared_z6    the deepest level z_L at all L default sites.
    #   reversed     z_i at site L+1-i (layers 18, 15, ..., 3 for z_1..z_6).
    #   output_level one module after the last expert layer, attending to all levels at once.
    alignment: Alignment = "default"
    # Cross-attention heads and head dim (our choice: the paper gives no sizes). Default: the action
    # expert's head count with a 128-wide head, i.e. a 1024-wide attention for the 1024-wide gemma_300m.
    num_heads: int = 8
    head_dim: int = 128
    # Initial value of the gate logit eta_j. Our choice: 0 gives sigma(eta) = 0.5, so the zero-initialised
    # output projection receives a useful gradient from the first step while the block is still identity.
    eta_init: float = 0.0

    def __post_init__(self):
        if self.alignment not in ALIGNMENTS:
            close = difflib.get_close_matches(str(self.alignment), ALIGNMENTS, n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"Unknown alignment {self.alignment!r}; expected one of {ALIGNMENTS}.{hint}")
        if self.num_heads < 1 or self.head_dim < 1:
            raise ValueError(f"num_heads and head_dim must be positive, got {self.num_heads}, {self.head_dim}")


class Sites(NamedTuple):
    """Static wiring: site j runs after expert layer `layers[j]` (0-indexed) and reads level `levels[j]`.

    `levels[j]` is None for the output-level module, which reads all levels concatenated.
    """

    layers: tuple[int, ...]
    levels: tuple[int | None, ...]


def injection_sites(alignment: Alignment, expert_depth: int, num_levels: int) -> Sites:
    """The layer/level pairing of each injection site (paper Sec. IV, Implementation Details).

    Worked example, depth 18, L = 6: default sites after 1-indexed layers 3, 6, 9, 12, 15, 18, i.e.
    0-indexed layers (2, 5, 8, 11, 14, 17), reading levels (0, 1, 2, 3, 4, 5); `reversed` reads
    (5, 4, 3, 2, 1, 0) at the same layers; `shared_z6` reads (5,) * 6; `output_level` is one site at
    layer 17 reading every level.
    """
    if expert_depth < num_levels and alignment != "output_level":
        raise ValueError(
            f"alignment {alignment!r} needs at least one action-expert layer per PSR level: "
            f"expert depth {expert_depth} < {num_levels} levels"
        )
    if alignment == "output_level":
        return Sites(layers=(expert_depth - 1,), levels=(None,))
    # Even spacing: level i (1-indexed) after layer round(i * depth / L); exact 3i for depth 18, L = 6.
    layers = tuple(int(round(i * expert_depth / num_levels)) - 1 for i in range(1, num_levels + 1))
    levels: tuple[int | None, ...]
    if alignment == "default":
        levels = tuple(range(num_levels))
    elif alignment == "reversed":
        levels = tuple(range(num_levels - 1, -1, -1))
    elif alignment == "shared_z6":
        levels = (num_levels - 1,) * num_levels
    else:  # pragma: no cover - InjectionConfig validates the name
        raise ValueError(f"Unknown alignment {alignment!r}")
    return Sites(layers=layers, levels=levels)


class InjectionCache(NamedTuple):
    """Per-site keys/values derived from Z once per request."""

    k: Float[Array, "J B N H K"]
    v: Float[Array, "J B N H K"]
    mask: Bool[Array, "B N"]


def _rms_norm(x: jax.Array, scale: jax.Array) -> jax.Array:
    # Same form as the Gemma norms it sits between: float32 variance, (1 + scale) with zero-init scale.
    x32 = x.astype(jnp.float32)
    normed = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + 1e-6)
    return (normed * (1.0 + scale.astype(jnp.float32))).astype(x.dtype)


class InjectionBlocks(nn.Module):
    """All J gated cross-attention blocks, their parameters stacked along a leading site axis."""

    config: InjectionConfig
    sites: Sites
    expert_width: int
    z_width: int
    dtype: jnp.dtype = jnp.float32

    def setup(self):
        c = self.config
        n_sites = len(self.sites.layers)
        fan_in = nn.initializers.lecun_normal(in_axis=1, out_axis=(2, 3), batch_axis=(0,))
        self.query_norm = self.param("query_norm", nn.initializers.zeros, (n_sites, self.expert_width))
        self.q_proj = self.param("q_proj", fan_in, (n_sites, self.expert_width, c.num_heads, c.head_dim))
        self.k_proj = self.param("k_proj", fan_in, (n_sites, self.z_width, c.num_heads, c.head_dim))
        self.v_proj = self.param("v_proj", fan_in, (n_sites, self.z_width, c.num_heads, c.head_dim))
        # Zero-init output projection: identity at init (contract 2).
        self.out_proj = self.param("out_proj", nn.initializers.zeros, (n_sites, c.num_heads, c.head_dim, self.expert_width))
        self.eta = self.param("eta", nn.initializers.constant(c.eta_init), (n_sites,))

    def precompute(self, z: Float[Array, "L B N D"], z_mask: Bool[Array, "B N"]) -> InjectionCache:
        """Keys/values for every site from Z (done once per `sample_actions` call)."""
        num_levels, batch, n_tok, _ = z.shape
        if self.sites.levels == (None,):
            # Output-level module: one site that attends to every level's tokens.
            z_sel = jnp.transpose(z, (1, 0, 2, 3)).reshape(1, batch, num_levels * n_tok, z.shape[-1])
            mask = jnp.tile(z_mask, (1, num_levels))
        else:
            z_sel = z[jnp.asarray(self.sites.levels)]
            mask = z_mask
        z_sel = z_sel.astype(self.dtype)
        k = jnp.einsum("JBND,JDHK->JBNHK", z_sel, self.k_proj.astype(self.dtype))
        v = jnp.einsum("JBND,JDHK->JBNHK", z_sel, self.v_proj.astype(self.dtype))
        return InjectionCache(k=k, v=v, mask=mask)

    def apply_site(self, j: int | Array, h: Float[Array, "B S W"], cache: InjectionCache) -> Float[Array, "B S W"]:
        """Eq. (3) at site j (a Python int, or a traced int32 inside the action expert's layer scan):
        h + sigma(eta_j) * CA_j(Norm(h), z_j, z_j)."""
        q = _rms_norm(h, self.query_norm[j])
        q = jnp.einsum("BSW,WHK->BSHK", q.astype(self.dtype), self.q_proj[j].astype(self.dtype))
        q = q * (self.config.head_dim**-0.5)
        logits = jnp.einsum("BSHK,BNHK->BHSN", q, cache.k[j], preferred_element_type=jnp.float32)
        logits = jnp.where(cache.mask[:, None, None, :], logits, _MASKED_LOGIT)
        probs = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        out = jnp.einsum("BHSN,BNHK->BSHK", probs, cache.v[j])
        out = jnp.einsum("BSHK,HKW->BSW", out, self.out_proj[j].astype(self.dtype))
        gate = jax.nn.sigmoid(self.eta[j].astype(jnp.float32))
        return (h.astype(jnp.float32) + gate * out.astype(jnp.float32)).astype(h.dtype)

    def __call__(self, z: Float[Array, "L B N D"], z_mask: Bool[Array, "B N"], h: Float[Array, "B S W"]):
        """Initialisation entry point: precompute and run every site once on `h`."""
        cache = self.precompute(z, z_mask)
        for j in range(len(self.sites.layers)):
            h = self.apply_site(j, h, cache)
        return h
