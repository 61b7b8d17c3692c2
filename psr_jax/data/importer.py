"""Foreign datasets (LeRobot, Open-X RLDS) -> our RLDS dataset plus per-task norm stats (`psr data import`).

Per source episode, streaming (one episode in memory at a time):

    1. the mapping (`mapping.py`) picks, reduces and concatenates the source keys into our streams; a key
       the source lacks, a shape the mapping does not fit and non-finite values are `EpisodeError`s naming
       the episode, the source step and the key;
    2. every stream is resampled to `fps` (`resample.py`: F/T and effort averaged over each target period
       when the source is faster, else interpolated; joint state interpolated linearly; images and
       actions from the nearest previous frame);
    3. an episode shorter than `min_steps` frames after resampling is an error (windows need
       max(k, p + 1) = 31 frames at the paper's horizons);
    4. the episode goes to `rlds.write_dataset` (atomic: an error or Ctrl-C leaves nothing at OUT), whose
       norm stats come from one streaming pass through `quantiles.QuantileSketch`, training split only.

With `skip_bad_episodes` an `EpisodeError` skips the episode instead (counted, with its message, in the
report). Reader errors are `source.SourceFileError`s (an `EpisodeError` naming the file): a missing,
truncated or corrupt parquet file, video or tfrecord shard stops the import with one line, or is skipped
with the episodes it held; nothing partial is written either way (step 4). Streams the mapping leaves out are stored with zero channels; the windows mask them
(`effort_mask` / `ft_mask` all False) and cameras it leaves out are masked images.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from psr_jax.data.episode import Episode, EpisodeError, EpisodeSpec
from psr_jax.data.images import resize_with_pad
from psr_jax.data.mapping import ImportMapping, Source
from psr_jax.data.quantiles import DEFAULT_K
from psr_jax.data.resample import NonMonotonic, Resampler
from psr_jax.data.schema import CAMERAS
from psr_jax.data.source import SourceEpisode

FORMATS: tuple[str, ...] = ("lerobot", "rlds")
PAPER_FPS = 30.0
PAPER_MIN_STEPS = 31  # max(k, p + 1) with the paper's k = p = 30


@dataclasses.dataclass
class ImportReport:
    source: str
    format: str
    fps: float
    source_fps: float
    episodes_read: int = 0
    episodes_written: int = 0
    skipped: list[dict[str, str]] = dataclasses.field(default_factory=list)
    source_frames: int = 0  # frames read from the source (episodes written or skipped)
    frames: int = 0  # frames written, at `fps`
    seconds: float = 0.0
    heldout_fraction: float = 0.0  # the fraction used (raised to 1 / n where the asked one holds out none)
    heldout_note: str = ""  # why it was raised, if it was
    heldout: list[str] = dataclasses.field(default_factory=list)  # the held-out episodes' source names

    @property
    def frames_per_second(self) -> float:
        """Import speed: source frames read (decoded, mapped, resampled, written) per wall-clock second."""
        return self.source_frames / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "num_skipped": len(self.skipped),
                "frames_per_second": round(self.frames_per_second, 1)}


def open_source(fmt: str, src: str | os.PathLike) -> Any:
    """The reader of a source directory: `lerobot.LeRobotDataset` or `rlds_source.RLDSSource`."""
    if fmt == "lerobot":
        from psr_jax.data.lerobot import LeRobotDataset

        return LeRobotDataset(src)
    if fmt == "rlds":
        from psr_jax.data.rlds_source import RLDSSource

        return RLDSSource(src)
    raise ValueError(f"unknown format {fmt!r}; expected one of {list(FORMATS)}")


def _get(src: SourceEpisode, key: str) -> np.ndarray:
    try:
        return src.get(key)
    except KeyError:
        raise EpisodeError(src.name, key, f"missing: the source has keys {sorted(src.keys)}") from None


def _per_step(src: SourceEpisode, key: str, x: np.ndarray) -> np.ndarray:
    if x.ndim < 1 or x.shape[0] != src.num_steps:
        raise EpisodeError(src.name, key, f"expected per-step values [{src.num_steps}, ...], got shape {list(x.shape)}")
    return x


def _stream(src: SourceEpisode, sources: tuple[Source, ...]) -> np.ndarray:
    parts = [np.zeros((src.num_steps, 0), np.float32)]
    for s in sources:
        raw = _per_step(src, s.key, np.asarray(_get(src, s.key)))
        try:
            x = s.apply(raw)
        except ValueError as e:
            raise EpisodeError(src.name, s.key, f"shape does not fit the mapping: {e}") from None
        bad = ~np.isfinite(x)
        if bad.any():
            step, ch = (int(i[0]) for i in np.nonzero(bad))
            raise EpisodeError(src.name, s.key, f"non-finite value {x[step, ch]} in channel {ch}", step)
        parts.append(x)
    return np.concatenate(parts, axis=1)


def _language(src: SourceEpisode, mapping: ImportMapping) -> str:
    if mapping.language_text is not None:
        return mapping.language_text
    if mapping.lerobot_task:
        if not src.task_text:
            raise EpisodeError(src.name, "task_index", "no task text for this episode (the mapping asks for LeRobot's task table)")
        return src.task_text
    raw = np.asarray(_get(src, mapping.language_key)).reshape(-1)
    values = sorted({v.decode() if isinstance(v, bytes) else str(v) for v in raw})
    values = [v for v in values if v] or [""]
    if len(values) != 1 or not values[0]:
        raise EpisodeError(src.name, mapping.language_key, f"expected one non-empty instruction per episode, got {values[:3]}")
    return values[0]


def convert_episode(src: SourceEpisode, mapping: ImportMapping, *, source_fps: float, fps: float = PAPER_FPS,
                    min_steps: int = PAPER_MIN_STEPS, image_size: int | None = None) -> Episode:
    """One source episode -> our validated `Episode` at `fps` (see the module docstring)."""
    if src.num_steps < 1:
        raise EpisodeError(src.name, "steps", "episode has no steps")
    streams = {name: _stream(src, sources) for name, sources in mapping.streams.items()}
    ts = src.timestamps if src.timestamps is not None else np.arange(src.num_steps) / source_fps
    try:
        rs = Resampler.build(ts, fps)
    except NonMonotonic as e:
        raise EpisodeError(src.name, "timestamp", str(e), e.step) from None
    n = rs.num_frames
    if n < min_steps:
        raise EpisodeError(src.name, "steps", f"{n} frames at {fps:g} fps ({src.num_steps} source steps at "
                           f"{source_fps:g} fps), shorter than the {min_steps} frames the windows need")
    images = {}
    for cam in (c for c in CAMERAS if c in mapping.cameras):
        key = mapping.cameras[cam]
        try:
            raw = _per_step(src, key, np.asarray(_get(src, key)))
        except EpisodeError:
            raise
        except (ValueError, OSError) as e:  # a video without a frame at a timestamp, an unreadable file
            raise EpisodeError(src.name, key, str(e), getattr(e, "step", None)) from None
        if raw.dtype != np.uint8 or raw.ndim != 4 or raw.shape[-1] != 3:
            raise EpisodeError(src.name, key, f"expected images uint8[T, H, W, 3], got {raw.dtype}{list(raw.shape)}")
        frames = rs.hold(raw)
        images[cam] = resize_with_pad(frames, image_size, image_size) if image_size else frames
    sizes = {cam: img.shape[1:3] for cam, img in images.items()}
    if len(set(sizes.values())) > 1:
        raise EpisodeError(src.name, mapping.cameras[next(iter(sizes))],
                           f"cameras differ in size {sizes}; pass --image-size P to resize them all to P x P")
    steps = np.arange(n)
    return Episode(
        images=images,
        ft=rs.average(streams["ft"]),
        joint_state=rs.linear(streams["joint_state"]),
        joint_effort=rs.average(streams["joint_effort"]),
        action=rs.hold(streams["action"]),
        reward=np.zeros(n, np.float32),
        is_first=steps == 0,
        is_last=steps == n - 1,
        is_terminal=steps == n - 1,
        language_instruction=_language(src, mapping),
        task=mapping.task,
        seed=int(src.index),
        success=mapping.success,
        name=src.name,
    ).validate(EpisodeSpec(cameras=tuple(images), ft_channels=None))


def import_dataset(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    fmt: str,
    mapping: ImportMapping,
    fps: float = PAPER_FPS,
    heldout_fraction: float = 0.1,
    skip_bad_episodes: bool = False,
    min_steps: int = PAPER_MIN_STEPS,
    image_size: int | None = None,
    name: str | None = None,
    overwrite: bool = False,
    sketch_k: int = DEFAULT_K,
    on_episode: Callable[[ImportReport], None] | None = None,
    on_start: Callable[[int], None] | None = None,
) -> ImportReport:
    """Imports SRC into OUT (see the module docstring); returns the report (also in OUT's manifest)."""
    from psr_jax.data.rlds import write_dataset

    reader = open_source(fmt, src)
    source_fps = mapping.fps if mapping.fps is not None else getattr(reader, "fps", None)
    if source_fps is None:
        raise ValueError(f"{src}: the source rate is unknown; RLDS datasets need \"fps\" in the mapping file")
    if on_start is not None:
        on_start(len(reader))
    fraction, note = heldout_rule(len(reader), heldout_fraction)
    report = ImportReport(source=str(src), format=fmt, fps=float(fps), source_fps=float(source_fps),
                          heldout_fraction=fraction, heldout_note=note)
    start = time.perf_counter()
    spec_holder: dict[str, EpisodeSpec] = {}

    def episodes() -> Iterator[Episode]:
        for s in reader.episodes():
            report.episodes_read += 1
            report.source_frames += s.num_steps
            try:
                if s.error is not None:  # the reader could not read it (a missing, truncated or corrupt file)
                    raise s.error
                ep = convert_episode(s, mapping, source_fps=source_fps, fps=fps, min_steps=min_steps, image_size=image_size)
                if "spec" not in spec_holder:
                    spec_holder["spec"] = EpisodeSpec.of(ep)
                ep.validate(spec_holder["spec"])
            except EpisodeError as e:
                if not skip_bad_episodes:
                    raise
                report.skipped.append({"episode": s.name, "error": str(e)})
            else:
                report.episodes_written += 1
                report.frames += ep.num_steps
                yield ep
            finally:
                report.seconds = time.perf_counter() - start
                if on_episode is not None:
                    on_episode(report)
        if not report.episodes_written:
            raise ValueError(f"{src}: no episode could be imported ({len(report.skipped)} skipped); first error: "
                             f"{report.skipped[0]['error'] if report.skipped else 'the source has no episodes'}")

    def extra() -> dict[str, Any]:
        report.seconds = time.perf_counter() - start
        return {"import": report.to_json() | {"mapping": dataclasses.asdict(mapping)}}

    out_name = name or _dataset_name(out)
    path = write_dataset(out, episodes(), name=out_name, heldout_fraction=fraction, overwrite=overwrite,
                         quantile_sketch_k=sketch_k, manifest_extra=extra,
                         spec=EpisodeSpec(cameras=tuple(c for c in CAMERAS if c in mapping.cameras), ft_channels=None),
                         delta_action_mask=mapping.delta_action_mask, action_space=mapping.action_space,
                         input_channel_masks=None if mapping.input_channel_masks is None
                         else {mapping.task: mapping.input_channel_masks})
    report.seconds = time.perf_counter() - start
    manifest = json.loads((path / "psr_dataset.json").read_text())
    report.heldout = [e["name"] for e in manifest["episodes"] if e["split"] == "heldout"]
    return report


def heldout_rule(num_episodes: int, fraction: float) -> tuple[float, str]:
    """The held-out fraction an import of `num_episodes` (one task) uses, and a note when it differs.

    Training needs a held-out episode (`psr train` evaluates on it): with a positive fraction that rounds
    to no episode (0.1 of 3), the fraction becomes 1 / n, which holds out exactly one episode (the middle
    one by `rlds.heldout_by_fraction`); an import of one episode cannot spare one and is refused.
    A fraction of 0 is taken as asked (no held-out split; `psr train` will refuse the dataset).
    """
    if fraction <= 0 or num_episodes == 0:
        return fraction, ""
    if num_episodes == 1:
        raise ValueError(f"--heldout-fraction {fraction:g} of 1 episode: the only episode cannot be both held out "
                         "and trained on; import more episodes (or pass --heldout-fraction 0: no held-out split)")
    if np.floor(num_episodes * fraction + 0.5) >= 1:
        return fraction, ""
    used = 1.0 / num_episodes
    return used, (f"--heldout-fraction {fraction:g} of {num_episodes} episodes rounds to none; holding out one "
                  f"(fraction 1/{num_episodes})")


def _dataset_name(out: str | os.PathLike) -> str:
    import re

    base = re.sub(r"[^a-z0-9_]", "_", os.path.basename(os.path.abspath(out)).lower()).strip("_")
    return base if re.fullmatch(r"[a-z][a-z0-9_]*", base or "") else f"imported_{base}".rstrip("_")
