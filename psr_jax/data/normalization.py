"""Per-task quantile normalization of the sensor streams and actions (ARCHITECTURE.md contract 8).

Each task has its own openpi `norm_stats.json` (q01/q99 per channel, training split only; written by
`rlds.write_dataset`). `TaskNormalizer.normalize_episode` maps a whole episode's streams once, before any
window is cut, so histories (t-h+1..t), targets (future F/T and effort t+1..t+p, the displacement
s_{t+p} - s_t) and action chunks are normalized by the very same numbers; evaluation uses the same object
to map a policy's observations in and its actions back out (`unnormalize_actions`).

The arithmetic is openpi's (`openpi_bridge.norm_stats.quantile_normalize`):
    y = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1

The displacement target has statistics of its own (paper, Implementation Details: "F/T, joint-effort,
and displacement channels use per-channel quantile normalization using q01, q99 from each task's
training set"): q01/q99 of the raw terminal displacement s_{t+p} - s_t (joint units) over every training
window whose t+p lies inside its episode, under the extra key `displacement_p{p}` of the task's
`norm_stats.json` (openpi's reader loads it like any other key; its transforms skip keys absent from the data). The stats depend on
the prediction horizon p, hence p in the key: `write_dataset` stores them for its `displacement_horizons`
(default the paper's p = 30), and a loader whose p has no stored key computes them from the dataset's
training split (`with_displacement_stats`); a normalizer without the key for the window's p refuses to
cut windows (an error naming the key), so a target is never normalized with another horizon's numbers.
The persistence baseline's "zero displacement" is normalize(0) in that same space (`displacement_zero`).

Delta actions (`delta_actions.py`) follow the same pattern: the stats of a[t+i] - s[t] over the training
split's chunks of horizon k under the extra key `actions_delta_k{k}`; `action_stats(task, mask, k)` is the
per-channel choice between them and the absolute `actions` stats that a window's targets and a policy's
outputs are (un)normalized with.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from jaxtyping import Float

from openpi_bridge.norm_stats import NormStats, compute_norm_stats, quantile_normalize, quantile_unnormalize
from psr_jax.data.delta_actions import compute_delta_stats, delta_key, effective_action_stats, is_delta
from psr_jax.data.episode import Episode, EpisodeError


def displacement_key(p: int) -> str:
    """The norm-stats key of the terminal-displacement stats for prediction horizon p."""
    if int(p) < 1:
        raise ValueError(f"prediction horizon must be >= 1, got {p}")
    return f"displacement_p{int(p)}"


def terminal_displacements(joint_state: Float[np.ndarray, "t j"], p: int) -> Float[np.ndarray, "n j"]:
    """s_{t+p} - s_t (raw joint units) for every t with t+p <= T-1 (the windows whose target is valid)."""
    s = np.asarray(joint_state, np.float64)
    return s[p:] - s[:-p] if s.shape[0] > p else np.zeros((0, s.shape[-1]))


def compute_displacement_stats(joint_states: Iterable[np.ndarray], p: int, *, task: str = "?") -> NormStats:
    """Per-channel stats of the terminal displacement over the given (training) episodes' joint states."""
    parts = [terminal_displacements(s, p) for s in joint_states]
    values = np.concatenate(parts) if parts else np.zeros((0, 0))
    if values.shape[0] < 2:
        raise ValueError(f"task {task!r}: displacement stats for p={p} need at least 2 windows with t+p inside the "
                         f"episode, got {values.shape[0]} (episodes of {[len(s) for s in joint_states]} steps)")
    return compute_norm_stats(values, key=f"{task}/{displacement_key(p)}")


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

    def has_displacement_stats(self, task: str, p: int) -> bool:
        return displacement_key(p) in self.task_stats(task)

    def displacement_stats(self, task: str, p: int, *, episode: str = "?") -> NormStats:
        """The task's terminal-displacement stats for horizon p; an error naming the key if there are none."""
        stats, key = self.task_stats(task, episode=episode), displacement_key(p)
        if key not in stats:
            have = sorted(k for k in stats if k.startswith("displacement_p"))
            raise EpisodeError(episode, f"norm_stats/{task}/{key}",
                               f"no displacement stats for prediction horizon p={p} (have {have or 'none'}); compute "
                               f"them from the training split: TaskNormalizer.with_displacement_stats(episodes, {p}), "
                               f"or write the dataset with displacement_horizons=({p},)")
        return stats[key]

    def normalize_displacement(self, task: str, p: int, d: Float[np.ndarray, "... j"], *, episode: str = "?") -> Float[np.ndarray, "... j"]:
        """A raw terminal displacement s_{t+p} - s_t (joint units) in the normalized target space."""
        return quantile_normalize(np.asarray(d, np.float32), self.displacement_stats(task, p, episode=episode),
                                  key=displacement_key(p)).astype(np.float32)

    def displacement_zero(self, task: str, p: int) -> Float[np.ndarray, " j"]:
        """normalize(0) per joint: the persistence baseline's "zero displacement" in the target space."""
        j = self.displacement_stats(task, p).num_channels
        return self.normalize_displacement(task, p, np.zeros((j,), np.float32))

    def with_displacement_stats(self, episodes: Iterable[Episode], p: int) -> TaskNormalizer:
        """A copy with `displacement_p{p}` computed from `episodes` (pass the TRAINING split) for each task
        met among them; stats already present for p are kept."""
        states: dict[str, list[np.ndarray]] = {}
        for ep in episodes:
            if not self.has_displacement_stats(ep.task, p):
                states.setdefault(ep.task, []).append(np.asarray(ep.joint_state))
        if not states:
            return self
        new = {t: dict(s) for t, s in self.stats.items()}
        for task, ss in states.items():
            new[task][displacement_key(p)] = compute_displacement_stats(ss, p, task=task)
        return TaskNormalizer(new)

    def has_delta_stats(self, task: str, k: int) -> bool:
        return delta_key(k) in self.task_stats(task)

    def action_stats(self, task: str, delta_mask: Any = None, horizon: int | None = None, *,
                     episode: str = "?") -> NormStats:
        """The stats actions are (un)normalized with: the absolute `actions` stats, or, with a delta mask
        (any True), per channel the delta stats `actions_delta_k{horizon}` where the mask is True."""
        stats = self.task_stats(task, episode=episode)
        if not is_delta(delta_mask):
            return stats["actions"]
        if horizon is None:
            raise ValueError("action_stats: a delta mask needs the action horizon k (its stats depend on k)")
        key = delta_key(horizon)
        if key not in stats:
            have = sorted(k for k in stats if k.startswith("actions_delta_k"))
            raise EpisodeError(episode, f"norm_stats/{task}/{key}",
                               f"no delta-action stats for action horizon k={horizon} (have {have or 'none'}); compute "
                               f"them from the training split: TaskNormalizer.with_delta_stats(episodes, {horizon}), "
                               f"or psr data stats DIR --recompute")
        return effective_action_stats(stats["actions"], stats[key], delta_mask)

    def with_delta_stats(self, episodes: Iterable[Episode], k: int) -> TaskNormalizer:
        """A copy with `actions_delta_k{k}` computed from `episodes` (pass the TRAINING split) for each task
        met among them; stats already present for k are kept."""
        pairs: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        for ep in episodes:
            if not self.has_delta_stats(ep.task, k):
                pairs.setdefault(ep.task, []).append((np.asarray(ep.action), np.asarray(ep.joint_state)))
        if not pairs:
            return self
        new = {t: dict(s) for t, s in self.stats.items()}
        for task, ps in pairs.items():
            new[task][delta_key(k)] = compute_delta_stats(ps, k, task=task)
        return TaskNormalizer(new)

    def unnormalize_actions(self, task: str, actions: Float[np.ndarray, "... a"], *, delta_mask: Any = None,
                            horizon: int | None = None) -> Float[np.ndarray, "... a_raw"]:
        """A model's normalized action chunk (padded to the model's dimension A) back to raw robot actions
        (in the model's action space: deltas on the channels of `delta_mask`, see `delta_actions.to_absolute`)."""
        stats = self.action_stats(task, delta_mask, horizon)
        a_raw = stats.num_channels
        if actions.shape[-1] < a_raw:
            raise ValueError(f"actions: expected at least {a_raw} channels (task {task!r}), got shape {list(actions.shape)}")
        return quantile_unnormalize(np.asarray(actions[..., :a_raw], np.float32), stats, key="actions")
