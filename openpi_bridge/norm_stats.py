"""openpi's normalization statistics: the ``norm_stats.json`` file and quantile normalization.

File layout (openpi ``src/openpi/shared/normalize.py``, a pydantic dump with ``indent=2``)::

    {"norm_stats": {KEY: {"mean": [c floats], "std": [c floats],
                          "q01": [c floats] | null, "q99": [c floats] | null}}}

``KEY`` is a data key (``"state"``, ``"actions"``, ``"ft"``, ...); nested data keys are joined with
``"/"`` as openpi's ``flatten_dict`` does. openpi keeps one file per dataset (here: per task); the stats
of a key are per channel (the last axis of the data).

Quantile normalization (ARCHITECTURE.md contract 8, openpi ``transforms.Normalize(use_quantiles=True)``)
maps the 1st..99th percentile range of each channel onto [-1, 1]::

    y = (x - q01) / (q99 - q01 + 1e-6) * 2 - 1        x = (y + 1) / 2 * (q99 - q01 + 1e-6) + q01

Unlike openpi, which silently truncates the stats to the data's channel count (and passes extra channels
through when unnormalizing), a channel-count mismatch here is an error naming the key and both sizes:
stats computed for another robot or task layout must not be applied quietly.

Shape letters: ``c`` channels (last axis); ``...`` any leading axes (batch, time).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tempfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from openpi_bridge.errors import ExpectedError

# openpi's epsilon: keeps constant channels (q99 == q01) finite.
QUANTILE_EPS = 1e-6
# openpi's file name inside a norm-stats directory (``<assets>/<asset_id>/norm_stats.json``).
NORM_STATS_FILENAME = "norm_stats.json"

_FIELDS = ("mean", "std", "q01", "q99")


class NormStatsFormatError(ExpectedError, ValueError):
    """A norm_stats.json that is not openpi's format (unparsable, wrong layout, bad entries)."""


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Per-channel statistics of one data key, as openpi's ``NormStats``.

    All given fields share one shape (in practice ``(c,)``). ``q01``/``q99`` may be ``None`` (openpi allows
    z-score-only stats), but then quantile normalization refuses them.
    """

    mean: np.ndarray  # (c,)
    std: np.ndarray  # (c,)
    q01: np.ndarray | None = None  # (c,) 1st percentile
    q99: np.ndarray | None = None  # (c,) 99th percentile

    def __post_init__(self) -> None:
        shape = None
        for name in _FIELDS:
            value = getattr(self, name)
            if value is None:
                if name in ("mean", "std"):
                    raise ValueError(f"NormStats.{name} is required (got None)")
                continue
            arr = np.asarray(value)
            if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
                raise TypeError(f"NormStats.{name}: expected real numbers, got dtype {arr.dtype}")
            arr = arr.astype(np.float64)
            if arr.ndim == 0:
                raise ValueError(f"NormStats.{name}: expected an array of channels, got a scalar")
            if shape is None:
                shape = arr.shape
            elif arr.shape != shape:
                raise ValueError(f"NormStats.{name}: shape {arr.shape} differs from NormStats.mean's {shape}")
            object.__setattr__(self, name, arr)
        if (self.q01 is None) != (self.q99 is None):
            raise ValueError("NormStats: q01 and q99 must both be given or both be None")

    @property
    def num_channels(self) -> int:
        return int(self.mean.shape[-1])

    @property
    def has_quantiles(self) -> bool:
        return self.q01 is not None

    def to_json_dict(self) -> dict[str, Any]:
        return {name: None if (v := getattr(self, name)) is None else v.tolist() for name in _FIELDS}

    def allclose(self, other: NormStats, **kwargs: Any) -> bool:
        """Field-wise ``np.allclose`` (``None`` matches only ``None``)."""
        for name in _FIELDS:
            a, b = getattr(self, name), getattr(other, name)
            if (a is None) != (b is None):
                return False
            if a is not None and (a.shape != b.shape or not np.allclose(a, b, **kwargs)):
                return False
        return True


def compute_norm_stats(x: np.ndarray, *, key: str = "<array>") -> NormStats:
    """Exact per-channel stats of ``x`` (..., c) over every leading axis.

    openpi's ``RunningStats`` approximates the quantiles with 5,000-bin histograms so that it can stream;
    here the training split fits in memory, so ``q01``/``q99`` are exact (``np.quantile``, linear
    interpolation). ``std`` is the population standard deviation, as openpi's.
    """
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 0:
        raise ValueError(f"{key}: need an array with a channel axis, got a scalar")
    flat = arr.reshape(-1, arr.shape[-1])
    if flat.shape[0] < 2:
        raise ValueError(f"{key}: need at least 2 samples to compute stats, got {flat.shape[0]}")
    if not np.all(np.isfinite(flat)):
        bad = np.argwhere(~np.isfinite(flat))[0]
        raise ValueError(f"{key}: non-finite value {flat[tuple(bad)]} at sample {bad[0]}, channel {bad[1]}")
    q01, q99 = np.quantile(flat, [0.01, 0.99], axis=0)
    return NormStats(mean=flat.mean(axis=0), std=flat.std(axis=0), q01=q01, q99=q99)


# ----------------------------------------------------------------------------------------------------------
# norm_stats.json


def serialize_norm_stats(norm_stats: Mapping[str, NormStats]) -> str:
    """The JSON text of openpi's ``normalize.serialize_json``."""
    body = {}
    for key, stats in norm_stats.items():
        if not isinstance(stats, NormStats):
            raise TypeError(f"norm_stats[{key!r}]: expected NormStats, got {type(stats).__name__}")
        body[str(key)] = stats.to_json_dict()
    return json.dumps({"norm_stats": body}, indent=2)


def deserialize_norm_stats(text: str, *, source: str = "<string>") -> dict[str, NormStats]:
    """Parse openpi's ``norm_stats.json`` text; errors name ``source`` and the offending key."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise NormStatsFormatError(f"{source}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or not isinstance(data.get("norm_stats"), dict):
        found = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise NormStatsFormatError(f'{source}: expected {{"norm_stats": {{key: stats}}}}, found top level {found}')
    out = {}
    for key, entry in data["norm_stats"].items():
        if not isinstance(entry, dict):
            raise NormStatsFormatError(f"{source}: norm_stats[{key!r}] must be an object, got {type(entry).__name__}")
        unknown = sorted(set(entry) - set(_FIELDS))
        if unknown:
            raise NormStatsFormatError(
                f"{source}: norm_stats[{key!r}] has unknown fields {unknown}; expected {_FIELDS}"
            )
        try:
            out[key] = NormStats(**{name: entry.get(name) for name in _FIELDS})
        except (TypeError, ValueError) as e:
            raise NormStatsFormatError(f"{source}: norm_stats[{key!r}]: {e}") from e
    return out


def _resolve_file(path: str | os.PathLike) -> pathlib.Path:
    """A ``*.json`` path is the file itself; anything else is openpi's directory holding ``norm_stats.json``."""
    p = pathlib.Path(path)
    return p if p.suffix == ".json" else p / NORM_STATS_FILENAME


def save_norm_stats(path: str | os.PathLike, norm_stats: Mapping[str, NormStats]) -> pathlib.Path:
    """Write ``norm_stats.json`` (into directory ``path``, or to ``path`` itself if it ends in ``.json``).

    The file is written to a temporary sibling and renamed, so a reader never sees half a file.
    Returns the file written.
    """
    file = _resolve_file(path)
    text = serialize_norm_stats(norm_stats)
    file.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{file.name}.", dir=file.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, file)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise
    return file


def load_norm_stats(path: str | os.PathLike) -> dict[str, NormStats]:
    """Read openpi's ``norm_stats.json`` (a directory holding it, or the file itself)."""
    file = _resolve_file(path)
    if not file.is_file():
        raise FileNotFoundError(f"norm stats file not found: {file}")
    return deserialize_norm_stats(file.read_text(), source=str(file))


# ----------------------------------------------------------------------------------------------------------
# quantile normalization


def _quantiles(x: Any, stats: NormStats, key: str | None) -> tuple[Any, Any, Any]:
    """(x, q01, q99) in x's float dtype, after checking that the stats fit x's channels."""
    name = "<unnamed key>" if key is None else repr(key)
    if not isinstance(stats, NormStats):
        raise TypeError(f"{name}: expected NormStats, got {type(stats).__name__}")
    if not stats.has_quantiles:
        raise ValueError(f"{name}: norm stats have no q01/q99, so quantile normalization is impossible")
    shape = tuple(np.shape(x))
    if len(shape) == 0:
        raise ValueError(
            f"{name}: expected data with a channel axis (..., {stats.num_channels}), got a scalar"
        )
    if shape[-1] != stats.num_channels:
        raise ValueError(
            f"{name}: channel count mismatch: data has {shape[-1]} channels (shape {shape}), "
            f"norm stats have {stats.num_channels}"
        )
    if isinstance(x, jax.Array):
        # No float64 in jax by default: compute in the data's float dtype.
        dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32
        return x.astype(dtype), jnp.asarray(stats.q01, dtype), jnp.asarray(stats.q99, dtype)
    # numpy: compute in float64 as openpi does (float64 stats promote the data), cast back at the end.
    return np.asarray(x, dtype=np.float64), stats.q01, stats.q99


def _out_dtype(x: Any) -> Any:
    dtype = np.asarray(x).dtype if not isinstance(x, jax.Array) else x.dtype
    return dtype if np.issubdtype(dtype, np.floating) else np.float32


def quantile_normalize(x: Any, stats: NormStats, *, key: str | None = None) -> Any:
    """``(x - q01) / (q99 - q01 + 1e-6) * 2 - 1`` per channel of ``x`` (..., c).

    Works on numpy (computed in float64, returned in x's float dtype, float32 for integer data) and on jax
    arrays or tracers (computed in x's float dtype). ``key`` only names the data in error messages.
    """
    out_dtype = _out_dtype(x)
    xf, q01, q99 = _quantiles(x, stats, key)
    y = (xf - q01) / (q99 - q01 + QUANTILE_EPS) * 2.0 - 1.0
    return y.astype(out_dtype)


def quantile_unnormalize(y: Any, stats: NormStats, *, key: str | None = None) -> Any:
    """Inverse of :func:`quantile_normalize`: ``(y + 1) / 2 * (q99 - q01 + 1e-6) + q01``."""
    out_dtype = _out_dtype(y)
    yf, q01, q99 = _quantiles(y, stats, key)
    x = (yf + 1.0) / 2.0 * (q99 - q01 + QUANTILE_EPS) + q01
    return x.astype(out_dtype)


def _apply(data: Mapping[str, Any], norm_stats: Mapping[str, NormStats], fn: Any, prefix: str) -> dict:
    out = {}
    for k, v in data.items():
        path = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out[k] = _apply(v, norm_stats, fn, f"{path}/")
        elif path in norm_stats:
            out[k] = fn(v, norm_stats[path], key=path)
        else:
            out[k] = v
    return out


def _flat_keys(data: Mapping[str, Any], prefix: str = "") -> set[str]:
    keys = set()
    for k, v in data.items():
        path = f"{prefix}{k}"
        keys |= _flat_keys(v, f"{path}/") if isinstance(v, Mapping) else {path}
    return keys


def _apply_tree(data: Mapping[str, Any], norm_stats: Mapping[str, NormStats], fn: Any, strict: bool) -> dict:
    if strict:
        missing = sorted(set(norm_stats) - _flat_keys(data))
        if missing:
            raise KeyError(
                f"norm stats keys {missing} not found in the data (data keys: {sorted(_flat_keys(data))})"
            )
    return _apply(data, norm_stats, fn, "")


def normalize_tree(
    data: Mapping[str, Any], norm_stats: Mapping[str, NormStats], *, strict: bool = True
) -> dict:
    """Quantile-normalize every leaf of a nested dict whose '/'-joined path has stats; others pass through.

    ``strict`` (default) demands that every stats key is present in ``data``.
    """
    return _apply_tree(data, norm_stats, quantile_normalize, strict)


def unnormalize_tree(
    data: Mapping[str, Any], norm_stats: Mapping[str, NormStats], *, strict: bool = True
) -> dict:
    """Inverse of :func:`normalize_tree`."""
    return _apply_tree(data, norm_stats, quantile_unnormalize, strict)
