"""Temporal ensembling of overlapping action chunks (ACT: Zhao et al. 2023, "Learning Fine-Grained Bimanual
Manipulation with Low-Cost Hardware", Sec. IV), one policy option shared by `psr sim eval` and `psr serve`.

A chunk policy queried at control step q returns k actions for steps q, q+1, ..., q+k-1. When it is queried
again before its chunk runs out, several stored chunks predict an action for the same step s. Temporal
ensembling executes their weighted mean: the chunks that cover s (q <= s < q + k), ordered by query step,
oldest first, get the weights

    w_i = exp(-m * i) / sum_j exp(-m * j),    i = 0 for the oldest prediction,

so m = 0 is the plain mean and m > 0 trusts older predictions more (ACT's convention: "w_0 is the weight
for the oldest action"; ACT uses m = 0.01 per step, querying every step). The actions are ABSOLUTE joint
targets, what a policy's `infer` returns (a delta-action policy has already added its state there), so
chunks queried at different states mean the same thing and can be averaged.

Replan interval R (query every R control steps): between two queries no chunk is added, so the actions
for steps t, ..., t + R - 1 are all known at query step t. `TemporalEnsembler.update` therefore returns a
whole ensembled chunk: row i is the ensemble of every stored chunk (the new one included) for step t + i.
Executing its first min(R, k) rows open loop, as the evaluator does with any chunk, runs exactly ACT's
per-step ensemble; rows past the next query are provisional (the next query adds a chunk to them). R = 1
is ACT's setting; R >= k never overlaps two chunks, and then ensembling changes nothing.

Control steps are counted as `psr_eval.sim.evaluate.rollout` and `psr serve`'s server-kept history count
them: a query (`update`, `infer`) is one step and so is every frame in between (`observe`); `reset` starts
an episode at step 0 with no stored chunk.

No model code here: pure numpy, used by `EnsembledPolicy` (any openpi-style policy, e.g. in `psr sim eval`)
and by `psr serve` (one `TemporalEnsembler` per connection).

Shape letters: k chunk length (action horizon), J robot joints.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from jaxtyping import Float

from psr_jax.cli_types import nonnegative_float


@dataclasses.dataclass(frozen=True)
class EnsembleConfig:
    """Temporal ensembling of overlapping chunks (module docstring). Off (no config) is plain chunking."""

    decay: float = 0.01  # m, per query of age (>= 0): w_i = exp(-m i), i = 0 for the oldest prediction

    def __post_init__(self) -> None:
        if not (math.isfinite(self.decay) and self.decay >= 0):
            raise ValueError(f"ensemble decay m must be a finite number >= 0, got {self.decay}")

    def weights(self, n: int) -> Float[np.ndarray, " n"]:
        """The normalized weights of n predictions of one step, oldest first."""
        w = np.exp(-self.decay * np.arange(n, dtype=np.float64))
        return w / w.sum()


def add_ensemble_flag(parser: argparse.ArgumentParser, note: str = "") -> None:
    """`--ensemble-decay M` (default None: off), the one spelling of this option in every command."""
    parser.add_argument("--ensemble-decay", type=nonnegative_float, default=None, metavar="M",
                        help="temporal ensembling of overlapping chunks (ACT): weights exp(-M i), i = 0 the oldest "
                             f"prediction{note} (default: off)")


def config_from_flag(decay: float | None) -> EnsembleConfig | None:
    """`--ensemble-decay`'s value -> the option (None: off)."""
    return None if decay is None else EnsembleConfig(decay=decay)


def ensembled_name(base: str, config: EnsembleConfig) -> str:
    """The name an evaluation gives `base` under temporal ensembling, e.g. psr_vla+ensemble0.01."""
    return f"{base}+ensemble{config.decay:g}"


class TemporalEnsembler:
    """One episode's stored chunks and control-step clock (see the module docstring)."""

    def __init__(self, config: EnsembleConfig):
        self.config = config
        self.reset()

    def reset(self) -> None:
        """A new episode: step 0, no stored chunk."""
        self.step = 0  # the control step of the next observe / update
        self._chunks: list[tuple[int, np.ndarray]] = []  # (query step q, float64[k, J]), oldest first

    def observe(self) -> None:
        """A control step without a query (a frame between replans)."""
        self.step += 1

    def covering(self, step: int) -> list[np.ndarray]:
        """The stored predictions for `step` (float64[J] each), oldest first."""
        return [chunk[step - q] for q, chunk in self._chunks if q <= step < q + len(chunk)]

    def action(self, step: int) -> Float[np.ndarray, " J"]:
        """The ensembled action for `step` from the chunks stored now."""
        preds = self.covering(step)
        if not preds:
            raise ValueError(f"no stored chunk covers step {step} (stored: {[q for q, _ in self._chunks]})")
        return self.config.weights(len(preds)) @ np.stack(preds)

    def update(self, chunk: Float[np.ndarray, "k J"]) -> Float[np.ndarray, "k J"]:
        """Stores the chunk queried at this step and returns the ensembled chunk for steps step .. step + k - 1
        (in the chunk's float dtype); then the clock advances one step."""
        chunk = np.asarray(chunk)
        if chunk.ndim != 2 or chunk.shape[0] < 1:
            raise ValueError(f"temporal ensemble: a chunk must have shape (k >= 1, J), got {chunk.shape}")
        t = self.step
        self._chunks = [(q, c) for q, c in self._chunks if q + len(c) > t]  # ended ones cover nothing from now on
        if self._chunks and self._chunks[-1][1].shape[1] != chunk.shape[1]:
            raise ValueError(f"temporal ensemble: chunk of {chunk.shape[1]} joints after chunks of "
                             f"{self._chunks[-1][1].shape[1]}")
        self._chunks.append((t, chunk.astype(np.float64)))
        out = np.stack([self.action(t + i) for i in range(len(chunk))])
        self.step += 1
        return out.astype(chunk.dtype if np.issubdtype(chunk.dtype, np.floating) else np.float64)


class EnsembledPolicy:
    """`policy` (openpi-style `infer(observation) -> {"actions": chunk}`) with its chunks temporally
    ensembled: `infer` returns the ensembled chunk (module docstring), `observe` counts a step between
    queries, `reset(episode)` starts an episode. Other keys of `infer`'s result pass through."""

    def __init__(self, policy: Any, config: EnsembleConfig):
        self.policy, self.config = policy, config
        self.name = ensembled_name(getattr(policy, "name", type(policy).__name__), config)
        self.ensembler = TemporalEnsembler(config)

    def reset(self, episode: Any = None) -> None:
        if hasattr(self.policy, "reset"):
            self.policy.reset(episode)
        self.ensembler.reset()

    def fork(self) -> EnsembledPolicy:
        """The same option around the wrapped policy's fork (its own history and noise counter), if it has one."""
        return EnsembledPolicy(self.policy.fork() if hasattr(self.policy, "fork") else self.policy, self.config)

    def infer(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        result = dict(self.policy.infer(observation))
        result["actions"] = self.ensembler.update(result["actions"])
        return result

    def observe(self, observation: Mapping[str, Any]) -> None:
        self.ensembler.observe()
        if hasattr(self.policy, "observe"):
            self.policy.observe(observation)
