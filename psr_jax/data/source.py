"""What a foreign-format reader (`lerobot.py`, `rlds_source.py`) hands the importer: one episode's raw keys.

Values are fetched lazily, key by key (`get`), so that a reader decodes only the videos and columns the
mapping names, and an episode's arrays are dropped once the importer has built our `Episode` from them:
memory stays bounded by one episode.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Collection
from typing import Any

import numpy as np

from psr_jax.data.episode import EpisodeError


class SourceFileError(EpisodeError):
    """A source file that cannot be read (missing, truncated, corrupt, not parquet / video / tfrecord).

    Its message is one line naming the file and what failed; as an `EpisodeError` it fails the import
    (one line, exit 2) or, with --skip-bad-episodes, skips the episodes the file held.
    """

    def __init__(self, path: Any, reason: str, episode: str = "?"):
        self.path, self.episode, self.key, self.step = str(path), episode, "file", None
        ValueError.__init__(self, f"{path}: {reason}" + (f" (episode {episode!r})" if episode != "?" else ""))


@dataclasses.dataclass
class SourceEpisode:
    index: int  # position in the source (LeRobot episode_index, or the RLDS record index)
    name: str  # how errors name it ("episode 3", "train[17]")
    num_steps: int
    keys: Collection[str]  # every key `get` can return
    fetch: Callable[[str], np.ndarray]  # key -> per-step values [T, ...] (or one per-episode value)
    timestamps: np.ndarray | None = None  # float64[T] seconds; None: step / fps
    task_text: str | None = None  # LeRobot: the episode's task from meta/tasks (its language instruction)
    error: EpisodeError | None = None  # the episode could not be read (a bad file): the importer raises it
    _cache: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def get(self, key: str) -> np.ndarray:
        if key not in self.keys:
            raise KeyError(key)
        if key not in self._cache:
            self._cache[key] = self.fetch(key)
        return self._cache[key]
