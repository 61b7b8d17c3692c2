"""pi0.5: plain pi0.5 fine-tuning, no F/T input (the paper's first row of Table I).

The same interface as every other method (so the one training / serving / evaluation path runs it); the
sensor history argument is accepted and ignored, and may be None.

No einsums here.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

from openpi_bridge.config import Pi05Config
from openpi_bridge.observation import Observation
from psr_jax.methods.base import OutputHeadMethod, SensorSpec

NAME = "pi05"


@dataclasses.dataclass(frozen=True)
class Pi05MethodConfig:
    pi05: Pi05Config
    sensors: SensorSpec | None = None  # pi0.5 reads no sensor history

    def __post_init__(self):
        if self.sensors is not None:
            raise ValueError("pi05: plain pi0.5 takes no sensor input (sensors must be None)")

    def replace(self, **changes: Any) -> Pi05MethodConfig:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Pi05Method(OutputHeadMethod):
    config: Pi05MethodConfig
    remat: bool = True

    name: ClassVar[str] = NAME
    key: ClassVar[str | None] = None  # the parameter tree is exactly openpi's

    def _validate(self, obs: Observation, sensors: Any) -> None:
        del sensors  # ignored: pi0.5 has no sensor input
        super()._validate(obs, None)
