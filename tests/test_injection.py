"""Injection blocks (Eq. (3)): wiring of every alignment mode, identity at init, masks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from psr_jax.injection import InjectionBlocks, InjectionConfig, injection_sites


def test_paper_sites_depth_18():
    s = injection_sites("default", 18, 6)
    # z_i after 1-indexed layer 3i (paper Sec. IV): 0-indexed 2, 5, ..., 17.
    assert s.layers == (2, 5, 8, 11, 14, 17)
    assert s.levels == (0, 1, 2, 3, 4, 5)
    assert injection_sites("reversed", 18, 6).levels == (5, 4, 3, 2, 1, 0)
    assert injection_sites("reversed", 18, 6).layers == s.layers
    assert injection_sites("shared_z6", 18, 6).levels == (5,) * 6
    assert injection_sites("output_level", 18, 6) == ((17,), (None,))


def test_even_spacing_other_depths():
    assert injection_sites("default", 6, 6).layers == (0, 1, 2, 3, 4, 5)
    assert injection_sites("default", 12, 6).layers == (1, 3, 5, 7, 9, 11)
    with pytest.raises(ValueError, match="expert depth 4 < 6"):
        injection_sites("default", 4, 6)


def test_unknown_alignment_suggests():
    with pytest.raises(ValueError, match="Did you mean 'reversed'"):
        InjectionConfig(alignment="reversd")


def _setup(alignment):
    cfg = InjectionConfig(alignment=alignment, num_heads=2, head_dim=8)
    blocks = InjectionBlocks(cfg, injection_sites(alignment, 6, 6), expert_width=16, z_width=12)
    rng = np.random.default_rng(0)
    z = jnp.asarray(rng.standard_normal((6, 2, 5, 12)), jnp.float32)
    z_mask = jnp.asarray([[True] * 5, [True, True, True, False, False]])
    h = jnp.asarray(rng.standard_normal((2, 3, 16)), jnp.float32)
    params = blocks.init(jax.random.key(0), z, z_mask, h)
    return blocks, params, z, z_mask, h


@pytest.mark.parametrize("alignment", ["default", "output_level"])
def test_identity_at_init_then_not(alignment):
    blocks, params, z, z_mask, h = _setup(alignment)
    run = jax.jit(blocks.apply)
    np.testing.assert_array_equal(np.asarray(run(params, z, z_mask, h)), np.asarray(h))
    bumped = jax.tree.map(lambda x: x, params)
    bumped["params"]["out_proj"] = jnp.full_like(params["params"]["out_proj"], 0.1)
    assert float(jnp.abs(run(bumped, z, z_mask, h) - h).max()) > 1e-3


def test_masked_z_tokens_do_not_matter_and_levels_route():
    blocks, params, z, z_mask, h = _setup("default")
    params["params"]["out_proj"] = jnp.full_like(params["params"]["out_proj"], 0.1)

    def site_out(z, j):
        cache = blocks.apply(params, z, z_mask, method=blocks.precompute)
        return blocks.apply(params, j, h, cache, method=blocks.apply_site)

    base = [site_out(z, j) for j in range(6)]
    # Changing masked tokens of item 1 changes nothing anywhere.
    z2 = z.at[:, 1, 3:].add(5.0)
    for j in range(6):
        np.testing.assert_array_equal(np.asarray(site_out(z2, j)), np.asarray(base[j]))
    # Perturbing level 2 changes only site 2 under the default alignment.
    z3 = z.at[2].add(1.0)
    changed = [float(jnp.abs(site_out(z3, j) - base[j]).max()) > 0 for j in range(6)]
    assert changed == [False, False, True, False, False, False]
