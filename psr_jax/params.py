"""Parameter shapes and counts of the PSR encoder and decoder (`jax.eval_shape`: nothing allocated), and init.

    >>> from psr_jax.config import get_config
    >>> count_encoder_params(get_config("paper"))   # ~1.17e9, the paper's encoder size (pi0.5 excluded)

`psr params --preset paper` reports these as the groups `psr_encoder` and `psr_decoder`.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from openpi_bridge.batched_random import batched_random
from psr_jax.config import PSRConfig
from psr_jax.decoder import PredictionDecoder
from psr_jax.encoder import PSREncoder


def encoder_input_specs(config: PSRConfig, batch: int = 1) -> tuple[jax.ShapeDtypeStruct, ...]:
    """Abstract encoder inputs (positional order of `PSREncoder.__call__`)."""
    c, f32, b = config, jnp.float32, jnp.bool_
    s = jax.ShapeDtypeStruct
    return (
        s((batch, c.num_cameras, c.image_tokens_per_camera, c.image_token_width), f32),
        s((batch, c.num_cameras), b),
        s((batch, c.history, c.ft_channels), f32),
        s((batch, c.history, c.action_dim), f32),
        s((batch, c.history, c.effort_channels), f32),
        s((batch, c.history), b),
        s((batch, c.action_dim), b),
    )


def decoder_input_specs(config: PSRConfig, batch: int = 1) -> tuple[jax.ShapeDtypeStruct, ...]:
    """Abstract decoder inputs (z, z_mask)."""
    c = config
    return (
        jax.ShapeDtypeStruct((c.num_layers, batch, c.num_tokens, c.width), c.compute_dtype),
        jax.ShapeDtypeStruct((batch, c.num_tokens), jnp.bool_),
    )


def encoder_param_shapes(config: PSRConfig) -> Any:
    """The encoder's parameter tree as ShapeDtypeStructs."""
    model = PSREncoder(config)
    return jax.eval_shape(lambda *a: model.init(jax.random.key(0), *a), *encoder_input_specs(config))["params"]


def decoder_param_shapes(config: PSRConfig) -> Any:
    """The decoder's parameter tree as ShapeDtypeStructs."""
    model = PredictionDecoder(config)
    return jax.eval_shape(lambda *a: model.init(jax.random.key(0), *a), *decoder_input_specs(config))["params"]


def _zeros(specs: tuple[jax.ShapeDtypeStruct, ...]) -> list[jax.Array]:
    return [jnp.zeros(s.shape, s.dtype) for s in specs]


def init_encoder_params(config: PSRConfig, key: jax.Array) -> Any:
    """Initialised encoder variables ({"params": ...}); parameters depend on the config only, not on B.

    Traced on batch-1 placeholder inputs inside one jit, so every caller with the same config compiles
    the same program (and hits the persistent compilation cache).
    """
    model = PSREncoder(config)
    return jax.jit(batched_random(lambda k: model.init(k, *_zeros(encoder_input_specs(config)))))(key)


def init_decoder_params(config: PSRConfig, key: jax.Array) -> Any:
    """Initialised decoder variables ({"params": ...}), like `init_encoder_params`."""
    model = PredictionDecoder(config)
    return jax.jit(batched_random(lambda k: model.init(k, *_zeros(decoder_input_specs(config)))))(key)


def count_params(tree: Any) -> int:
    return sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree))


def breakdown(tree: Any) -> dict[str, int]:
    """Parameter count per top-level submodule, sorted by name."""
    return {name: count_params(sub) for name, sub in sorted(tree.items())}


def count_encoder_params(config: PSRConfig) -> int:
    return count_params(encoder_param_shapes(config))


def count_decoder_params(config: PSRConfig) -> int:
    return count_params(decoder_param_shapes(config))
