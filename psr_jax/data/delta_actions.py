"""Delta actions (openpi's `DeltaActions` / `AbsoluteActions` convention) and their norm stats.

A per-channel delta mask m (bool[A_raw], True: relative) says which action channels the model predicts
relative to the joint state the chunk starts from. For the window at step t (chunk steps t .. t+k-1):

    delta[t+i, c] = a[t+i, c] - s[t, c]     where m[c]          (an arm joint: relative to the state at t)
    delta[t+i, c] = a[t+i, c]               where not m[c]      (a gripper: absolute, untouched)

Action channel c is relative to joint-state channel c (openpi: the first dims of the state), so a True
entry needs c < J. The conversion happens in raw robot units BEFORE normalization; the normalized
target is quantile-normalized with the task's *delta* stats on masked channels and the usual absolute
`actions` stats elsewhere (`effective_action_stats`). The inverse, `to_absolute`, turns a predicted chunk
back into absolute joint targets with the state at the step the chunk was asked for (`PSRPolicy.infer`,
`psr serve`, `psr sim eval`, `psr eval actions`).

Delta stats. q01/q99 (and mean/std) of a[t+i, c] - s[t, c] over every chunk element inside its episode
(t + i <= T - 1, i < k) of the training split, per channel c < min(A_raw, J) (the other channels hold
their absolute values), stored in the task's `norm_stats.json` under the extra key `actions_delta_k{k}`
beside openpi's absolute `actions` (as the displacement stats are stored). Storing every channel's delta
stats, whatever the dataset's mask, keeps one dataset's stats consistent under any mask override
(`--set data.delta_action_mask=...`): a mask only selects, per channel, which of the two stored stats apply.
The stats depend on the horizon k, hence k in the key; a loader whose k is not stored computes them from
the training split (`TaskNormalizer.with_delta_stats`).

A mask with no True entry (or none at all: old datasets and policies) is absolute everywhere, exactly
as before.

Both conversions compute in float64 (a float32 difference is exact there, so `to_absolute(to_delta(a, s),
s) == a` bit for bit) and return float64; callers cast.

Shape letters: t steps, k action horizon, a raw action dims, j joints.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
from jaxtyping import Bool, Float

from openpi_bridge.norm_stats import NormStats, compute_norm_stats

ACTION_SPACES: tuple[str, ...] = ("joint", "tcp_delta")
"""What a dataset's actions are: joint-position targets, or tool-tip deltas solved to joints by the env."""
DEFAULT_ACTION_SPACE = "joint"
STORED_HORIZONS: tuple[int, ...] = (10, 30)
"""Action horizons whose delta stats a dataset stores by default (sim_tiny's fixture k = 10, the paper's 30)."""


def delta_key(k: int) -> str:
    """The norm-stats key of the delta-action stats for action horizon k."""
    if int(k) < 1:
        raise ValueError(f"action horizon must be >= 1, got {k}")
    return f"actions_delta_k{int(k)}"


def resolve_mask(mask: Sequence[bool] | np.ndarray | None, action_dim: int, joint_dim: int | None = None,
                 *, where: str = "delta_action_mask") -> Bool[np.ndarray, " a"]:
    """A mask as bool[action_dim]: None / () is all False; a shorter mask is padded with False (openpi's
    `make_bool_mask` tail); longer, or True on a channel without a joint state (c >= joint_dim), is an error."""
    m = np.zeros(action_dim, bool)
    if mask is None:
        return m
    given = np.asarray(list(mask), dtype=bool).reshape(-1)
    if given.shape[0] > action_dim:
        raise ValueError(f"{where}: {given.shape[0]} entries for {action_dim} action channels")
    m[: given.shape[0]] = given
    if joint_dim is not None and np.any(m[joint_dim:]):
        raise ValueError(f"{where}: True on action channels {np.flatnonzero(m[joint_dim:]) + joint_dim}, which have no "
                         f"joint state (J = {joint_dim}) to be relative to")
    return m


def is_delta(mask: Sequence[bool] | np.ndarray | None) -> bool:
    return mask is not None and bool(np.any(np.asarray(list(mask), bool)))


def _offset(state: np.ndarray, mask: np.ndarray, a: int) -> np.ndarray:
    """s on the masked channels, 0 elsewhere, as [..., a] (state may be wider or narrower than a)."""
    s = np.asarray(state, np.float64)
    j = s.shape[-1]
    full = np.zeros((*s.shape[:-1], a))
    n = min(a, j)
    full[..., :n] = s[..., :n]
    return np.where(mask[:a], full, 0.0)


def to_delta(actions: Float[np.ndarray, "... k a"], state: Float[np.ndarray, "... j"],
             mask: Bool[np.ndarray, " a"]) -> Float[np.ndarray, "... k a"]:
    """Absolute chunk -> delta chunk: a - s on the masked channels (s the state the chunk starts from)."""
    a = np.asarray(actions, np.float64)
    return a - _offset(state, resolve_mask(mask, a.shape[-1]), a.shape[-1])[..., None, :]


def to_absolute(deltas: Float[np.ndarray, "... k a"], state: Float[np.ndarray, "... j"],
                mask: Bool[np.ndarray, " a"]) -> Float[np.ndarray, "... k a"]:
    """Delta chunk -> absolute chunk: d + s on the masked channels, the rest untouched (exact inverse)."""
    d = np.asarray(deltas, np.float64)
    return d + _offset(state, resolve_mask(mask, d.shape[-1]), d.shape[-1])[..., None, :]


def chunk_deltas(actions: Float[np.ndarray, "t a"], joint_state: Float[np.ndarray, "t j"],
                 k: int) -> Float[np.ndarray, "n a"]:
    """Every a[t+i] - s[t] (channels c < min(a, j); the others absolute) with i < k and t+i inside the
    episode: the values the delta stats are taken over."""
    act, s = np.asarray(actions, np.float64), np.asarray(joint_state, np.float64)
    t, a = act.shape
    all_mask = np.arange(a) < min(a, s.shape[-1])
    parts = [act[i:] - _offset(s[: t - i], all_mask, a) for i in range(min(k, t))]
    return np.concatenate(parts) if parts else np.zeros((0, a))


def compute_delta_stats(episodes: Iterable[tuple[np.ndarray, np.ndarray]], k: int, *, task: str = "?") -> NormStats:
    """Delta stats over (actions [T, a], joint_state [T, j]) pairs of the (training) episodes."""
    parts = [chunk_deltas(a, s, k) for a, s in episodes]
    values = np.concatenate(parts) if parts else np.zeros((0, 0))
    if values.shape[0] < 2:
        raise ValueError(f"task {task!r}: delta-action stats for k={k} need at least 2 chunk elements, got {values.shape[0]}")
    return compute_norm_stats(values, key=f"{task}/{delta_key(k)}")


def effective_action_stats(absolute: NormStats, delta: NormStats | None, mask: Bool[np.ndarray, " a"]) -> NormStats:
    """Per channel: the delta stats where the mask is True, the absolute `actions` stats elsewhere."""
    m = resolve_mask(mask, absolute.num_channels)
    if not m.any():
        return absolute
    if delta is None or delta.num_channels != absolute.num_channels:
        have = None if delta is None else delta.num_channels
        raise ValueError(f"delta-action stats: need {absolute.num_channels} channels, got {have}")
    pick = lambda f: np.where(m, getattr(delta, f), getattr(absolute, f))  # noqa: E731
    return NormStats(mean=pick("mean"), std=pick("std"), q01=pick("q01"), q99=pick("q99"))


def check_action_space(space: str, *, where: str = "action_space") -> str:
    if space not in ACTION_SPACES:
        raise ValueError(f"{where}: {space!r} is not one of {list(ACTION_SPACES)}")
    return space
