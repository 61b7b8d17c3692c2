"""The data/model boundary: a loader batch (`psr_jax.data.schema` keys) -> the model's inputs and targets.

    model_inputs(batch)     -> (pi0.5's `Observation`, the `SensorHistory`)      every method, every program
    training_targets(batch) -> Stage-1 targets of Eq. (1) with the channel masks

The one conversion used by the training step, the held-out metrics (`psr_jax.heldout`), the served policy
(`psr_train.policy`, after it builds a window from a live observation) and `psr eval`, so none of them can
read a batch differently.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from openpi_bridge.errors import ConfigError
from openpi_bridge.observation import Observation
from psr_jax.data.schema import CHANNEL_MASK_KEYS, TARGET_KEYS
from psr_jax.psr_vla import SensorHistory

OBSERVATION_KEYS: tuple[str, ...] = ("images", "image_masks", "state", "tokenized_prompt", "tokenized_prompt_mask")


def model_inputs(batch: Mapping[str, Any]) -> tuple[Observation, SensorHistory]:
    """A batch of windows (schema keys, leading axis B) -> pi0.5's `Observation` and the sensor history."""
    missing = [k for k in OBSERVATION_KEYS if k not in batch]
    if missing:
        raise ConfigError(f"batch lacks observation keys {missing} (build the loader with images and a tokenizer); "
                         f"has {sorted(batch)}")
    obs = Observation(
        images=dict(batch["images"]),
        image_masks=dict(batch["image_masks"]),
        state=batch["state"],
        tokenized_prompt=batch["tokenized_prompt"],
        tokenized_prompt_mask=batch["tokenized_prompt_mask"],
    )
    return obs, SensorHistory.from_batch(batch)


def training_targets(batch: Mapping[str, Any]) -> dict[str, Any]:
    """The Stage-1 targets of a batch (Eq. (1): future F/T, future effort, terminal displacement + masks)."""
    missing = [k for k in TARGET_KEYS if k not in batch]
    if missing:
        raise ConfigError(f"batch lacks target keys {missing}; has {sorted(batch)}")
    return {k: batch[k] for k in TARGET_KEYS} | {k: batch[k] for k in CHANNEL_MASK_KEYS if k in batch}
