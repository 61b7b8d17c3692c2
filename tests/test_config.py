"""PSRConfig presets: registry, suggestions on a miss, validation, dict round trip."""

from __future__ import annotations

import dataclasses

import pytest

from psr_jax.config import PRESETS, MoEConfig, PSRConfig, get_config


def test_presets_and_suggestion_on_miss():
    assert {"tiny", "paper"} <= set(PRESETS)
    with pytest.raises(ValueError, match=r"'papr' not found.*Did you mean 'paper'\?"):
        get_config("papr")


def test_overrides_frozen_and_round_trip():
    cfg = get_config("tiny", dtype="bfloat16")
    assert cfg.dtype == "bfloat16" and get_config("tiny").dtype == "float32"
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.width = 3  # type: ignore[misc]
    assert PSRConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match=r"unknown keys \['widht'\]"):
        PSRConfig.from_dict({**cfg.to_dict(), "widht": 4})


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: MoEConfig(num_experts=4, top_k=5), r"moe.top_k must be in \[1, num_experts=4\], got 5"),
        (lambda: PSRConfig(dtype="float16"), r"PSRConfig.dtype must be one of \['bfloat16', 'float32'\], got 'float16'"),
        (lambda: PSRConfig(history=0), r"PSRConfig.history must be >= 1, got 0"),
        (lambda: PSRConfig(sensor_frames_per_token=2), r"only 1 \(one token per frame\) is implemented"),
    ],
)
def test_invalid_fields_are_named(make, message):
    with pytest.raises(ValueError, match=message):
        make()
