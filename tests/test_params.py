"""Shape-only parameter counts: the paper preset has the paper's 1.17 B encoder parameters (+-3%)."""

from __future__ import annotations

import jax

from psr_jax import params
from psr_jax.config import get_config


def _closed_form_encoder(c) -> int:
    """The encoder's parameter count derived from the architecture (see encoder.py / streams.py / fusion.py)."""
    d, nh, f, e = c.width, c.num_heads * c.head_dim, c.mlp_dim, c.moe.num_experts
    attn = 4 * d * nh  # q, k, v, o
    dense_block = 2 * d + attn + 3 * d * f  # 2 RMSNorms, attention, gated FFN (gate, up, down)
    moe_block = 2 * d + attn + d * e + 3 * e * d * f  # router + E gated experts
    exchange = 3 * d + 2 * attn + 1  # x/b/b~ norms, CA_{b<-x}, CA_{x<-b}, gate eta
    w, a = c.image_token_width, c.action_dim
    slots = w + w * d + c.num_cameras * d + c.num_visual_slots * d + 2 * d + attn
    ft = c.ft_channels * d + d
    proprio = (2 * a + c.effort_channels) * d + d
    embeddings = c.history * d + 3 * d
    fusion = 2 * moe_block + dense_block + exchange
    return (
        slots + ft + proprio + embeddings + c.num_bottleneck * d
        + c.num_modality_layers * 3 * dense_block + c.num_fusion_layers * fusion + c.num_refinement_layers * dense_block
    )  # fmt: skip


def test_paper_encoder_has_1_17_billion_parameters():
    cfg = get_config("paper")
    n = params.count_encoder_params(cfg)
    assert abs(n - 1.17e9) <= 0.03 * 1.17e9, n
    assert n == _closed_form_encoder(cfg)
    assert cfg.history == 12 and cfg.horizon == 30 and cfg.ft_channels == 12 and cfg.effort_channels == 20
    assert cfg.action_dim == 32 and cfg.image_token_width == 2048 and cfg.num_cameras == 3
    assert (cfg.moe.num_experts, cfg.moe.top_k) == (4, 2)
    assert (cfg.loss.alpha, cfg.loss.beta, cfg.loss.gamma, cfg.loss.delta) == (1.0, 1.0, 0.1, 0.001)
    assert cfg.num_layers == 6
    dec = params.count_decoder_params(cfg)
    assert 1e7 < dec < 2e8, dec


def test_counts_are_shape_only_and_match_closed_form_at_tiny():
    cfg = get_config("tiny")
    tree = params.encoder_param_shapes(cfg)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree_util.tree_leaves(tree))
    assert params.count_params(tree) == _closed_form_encoder(cfg)
    assert sum(params.breakdown(tree).values()) == params.count_params(tree)
    assert params.count_encoder_params(cfg.replace(dtype="bfloat16")) == params.count_params(tree)
