"""Which parameters belong to which part of PSR-VLA, and what each training stage updates.

Top-level keys of the PSR-VLA parameter tree (ARCHITECTURE.md contract 1): pi0.5's own keys exactly as
openpi stores them, plus three new ones.

    group          top-level keys                                            Stage 1   Stage 2
    pi05           PaliGemma, action_in_proj, time_mlp_in, time_mlp_out,      frozen    trained
                   action_out_proj
    psr_encoder    psr_encoder                                                trained   trained
    psr_injection  psr_injection                                              unused    trained
    psr_decoder    psr_decoder                                                trained   frozen

The baselines beside PSR-VLA (`psr_jax.methods`) add one top-level key each, trained in Stage 2 (they
have no Stage 1; plain pi0.5 adds none):

    forcevla       forcevla       (ForceVLA's force token + FVLMoE head)      unused    trained
    forcevla2      forcevla2      (adapted ForceVLA2 pathway)                 unused    trained

Paper Sec. III-D: Stage 1 optimizes only the PSR encoder and the training-only prediction decoder;
Stage 2 fine-tunes everything except the decoder, which is not even part of the served policy.
Frozen leaves get no gradient and no optimizer state (contract 4): `split` hands the optimizer only the
trainable subtree. `frozen_used` narrows the frozen subtree to what the stage's loss reads, so that a step
is handed (and a device holds) only that: Stage 1 reads pi0.5's SigLIP alone (pi0.5 supplies the image
tokens, Sec. III-D), not its 2.9 B-parameter language model and action expert; Stage 2 reads nothing
frozen (the decoder is not part of the policy).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

PI05_KEYS: tuple[str, ...] = ("PaliGemma", "action_in_proj", "time_mlp_in", "time_mlp_out", "action_out_proj")
PSR_KEYS: tuple[str, ...] = ("psr_encoder", "psr_injection", "psr_decoder")
BASELINE_KEYS: tuple[str, ...] = ("forcevla", "forcevla2")
GROUPS: tuple[str, ...] = ("pi05", "psr_encoder", "psr_injection", "psr_decoder", *BASELINE_KEYS)

Stage = Literal["stage1", "stage2"]
TRAINABLE: Mapping[str, frozenset[str]] = {
    "stage1": frozenset({"psr_encoder", "psr_decoder"}),
    "stage2": frozenset({"pi05", "psr_encoder", "psr_injection", *BASELINE_KEYS}),
}


def group_of(top_key: str) -> str:
    """The part a top-level key belongs to; an unknown key is an error naming it."""
    if top_key in PI05_KEYS:
        return "pi05"
    if top_key in PSR_KEYS or top_key in BASELINE_KEYS:
        return top_key
    known = PI05_KEYS + PSR_KEYS + BASELINE_KEYS
    raise KeyError(f"parameter key {top_key!r} belongs to no PSR-VLA part; known: {known}")


def groups(params: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """{group: {top_key: subtree}} for the groups present in `params`."""
    out: dict[str, dict[str, Any]] = {}
    for key, sub in params.items():
        out.setdefault(group_of(key), {})[key] = sub
    return out


def _check_stage(stage: str) -> None:
    if stage not in TRAINABLE:
        raise ValueError(f"unknown stage {stage!r}; expected one of {sorted(TRAINABLE)}")


def is_trainable(top_key: str, stage: Stage) -> bool:
    _check_stage(stage)
    return group_of(top_key) in TRAINABLE[stage]


def split(params: Mapping[str, Any], stage: Stage) -> tuple[dict[str, Any], dict[str, Any]]:
    """(trainable, frozen) top-level subtrees for `stage`; `merge` is the inverse."""
    _check_stage(stage)
    trainable = {k: v for k, v in params.items() if is_trainable(k, stage)}
    frozen = {k: v for k, v in params.items() if not is_trainable(k, stage)}
    return trainable, frozen


# (top-level key, second-level key) subtrees of the frozen part that each stage's loss reads.
FROZEN_READS: Mapping[str, tuple[tuple[str, str], ...]] = {
    "stage1": (("PaliGemma", "img"),),  # SigLIP: `PSRVLA.stage1_loss` calls only `Pi05.embed_images`
    "stage2": (),
}


def frozen_used(frozen: Mapping[str, Any], stage: Stage) -> dict[str, Any]:
    """The part of `frozen` (from `split`) that `stage`'s loss reads; a missing subtree is an error naming it."""
    _check_stage(stage)
    out: dict[str, dict[str, Any]] = {}
    for top, sub in FROZEN_READS[stage]:
        if top not in frozen or sub not in frozen[top]:
            raise KeyError(f"{stage} reads frozen {top}/{sub}, which the frozen tree lacks (has {sorted(frozen)})")
        out.setdefault(top, {})[sub] = frozen[top][sub]
    return out


def merge(trainable: Mapping[str, Any], frozen: Mapping[str, Any]) -> dict[str, Any]:
    overlap = sorted(set(trainable) & set(frozen))
    if overlap:
        raise ValueError(f"keys both trainable and frozen: {overlap}")
    return {**frozen, **trainable}
