"""Per-task quantile normalization of the sensor streams and actions (ARCHITECTURE.md contract 8).

Each task has its own openpi `norm_stats.json` (q01/q99 per channel, training split only; written by
`rlds.write_dataset`). `TaskNormalizer.normalize_episode` maps a whole episode's streams once, before any
window is cut, so histories (t-h+1..t), targets (future F/T and effort t+1..t+p, the displacement
s_{t+p} - s_t) and action chunks are normalized by the very same numbers; evaluation uses the same object
to map a policy's observations in and its actions back out (`unnormalize_actions`).

The arithmetic is openpi's (`openpi_bridge.norm_stats.quantile_normalize`):
    y = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
from jaxtyping import Float

from openpi_bridge.norm_stats import NormStats, quantile_normalize, quantile_unnormalize
from psr_jax.data.episode import Episode, EpisodeError

NORM_KEYS: dict[str, str] = {"ft": "ft", "joint_state": "state", "joint_effort": "joint_effort", "action": "actions"}
"""Episode field -> key in norm_stats.json (openpi's names "state" and "actions" for the shared streams)."""


@dataclasses.dataclass(frozen=True, eq=False)
class TaskNormalizer:
    """Norm stats of every task: `stats[task][key]`, keys as in `NORM_KEYS.values()`."""

    stats: Mapping[str, Mapping[str, NormStats]]

    def task_stats(self, task: str, *, episode: str = "?") -> Mapping[str, NormStats]:
        if task not in self.stats:
            raise EpisodeError(episode, "episode_metadata/task", f"no norm stats for task {task!r}; tasks with stats: {sorted(self.stats)}")
        return self.stats[task]

    def check(self, episode: Episode) -> None:
        """Raises `EpisodeError` (naming the episode and the key) unless the task's stats fit the episode."""
        stats = self.task_stats(episode.task, episode=episode.name)
        for field, key in NORM_KEYS.items():
            if key not in stats:
                raise EpisodeError(episode.name, f"norm_stats/{episode.task}/{key}", f"missing; the stats have keys {sorted(stats)}")
            have, want = stats[key].num_channels, getattr(episode, field).shape[-1]
            if have != want or not stats[key].has_quantiles:
                why = "no q01/q99" if have == want else f"{have} channels, the episode's {field} has {want}"
                raise EpisodeError(episode.name, f"norm_stats/{episode.task}/{key}", f"mismatched norm stats: {why}")

    def normalize_episode(self, episode: Episode) -> dict[str, Float[np.ndarray, "t c"]]:
        """{field: float32[T, C]} for every field of `NORM_KEYS`, quantile-normalized with the task's stats."""
        self.check(episode)
        stats = self.stats[episode.task]
        return {f: quantile_normalize(getattr(episode, f), stats[k], key=k).astype(np.float32) for f, k in NORM_KEYS.items()}

    def normalize(self, task: str, field: str, x: Float[np.ndarray, "... c"]) -> Float[np.ndarray, "... c"]:
        """Normalizes one stream (`field` a key of `NORM_KEYS`), e.g. a live observation at evaluation."""
        key = NORM_KEYS[field]
        return quantile_normalize(np.asarray(x, np.float32), self.task_stats(task)[key], key=key)

    def unnormalize_actions(self, task: str, actions: Float[np.ndarray, "... a"]) -> Float[np.ndarray, "... a_raw"]:
        """A model's normalized action chunk (padded to the model's dimension A) back to raw robot actions."""
        stats = self.task_stats(task)["actions"]
        a_raw = stats.num_channels
        if actions.shape[-1] < a_raw:
            raise ValueError(f"actions: expected at least {a_raw} channels (task {task!r}), got shape {list(actions.shape)}")
        return quantile_unnormalize(np.asarray(actions[..., :a_raw], np.float32), stats, key="actions")
