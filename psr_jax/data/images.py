"""Camera images to the model's resolution and range, as pi0.5 does it, in numpy (data-loader side).

openpi resizes with `image_tools.resize_with_pad` (a port of `tf.image.resize_with_pad`): scale the image
by one factor so that it fits inside (height, width) without distortion, resize it with
`jax.image.resize(..., "linear")` (antialiased triangle filter when shrinking), round back to uint8, and
pad with black, centred (the odd pixel goes to the bottom / right). `Observation.from_dict` then maps
uint8 to [-1, 1] as x / 255 * 2 - 1. This module computes the same separable weight matrices in numpy
(float32, as jax does), so the loader's worker threads need no XLA compile per image shape. It agrees
with `jax.image.resize` on CPU to within one uint8 level, on ~1e-4 of the values for 128 -> 224 px (XLA
adds the float32 products in another order, so a value sitting on .5 can round the other way).

Einsum letters: h, w input rows/columns; H, W output rows/columns; c colour channels; t leading
(time/batch) axis.
"""

from __future__ import annotations

import functools

import numpy as np
from jaxtyping import Float, UInt8


@functools.lru_cache(maxsize=64)
def _linear_weights(in_size: int, out_size: int) -> np.ndarray:
    """float32[out, in]: jax.image's triangle-kernel weights (antialiased) for one axis."""
    scale = np.float32(out_size / in_size)
    inv = np.float32(1.0) / scale
    kernel_scale = max(inv, np.float32(1.0))  # widen the kernel only when shrinking (low-pass filter)
    centre = (np.arange(out_size, dtype=np.float32) + np.float32(0.5)) * inv - np.float32(0.5)
    dist = np.abs(centre[:, None] - np.arange(in_size, dtype=np.float32)[None, :]) / kernel_scale
    w = np.maximum(np.float32(0.0), np.float32(1.0) - dist)
    total = w.sum(axis=1, keepdims=True)
    w = np.where(np.abs(total) > 1000.0 * np.finfo(np.float32).eps, w / np.where(total != 0, total, 1), 0)
    inside = (centre >= -0.5) & (centre <= in_size - 0.5)
    w = np.where(inside[:, None], w, 0).astype(np.float32)
    w.setflags(write=False)  # cached and shared between threads
    return w


@functools.lru_cache(maxsize=64)
def _band(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The weight matrix as a band: (taps int[out, K], weights float32[out, K]), K = widest row.

    The triangle kernel touches 2 inputs per output when enlarging (about 2 in/out when shrinking), so
    a few gather-multiply-adds replace the dense product: no BLAS, whose thread pool oversubscribes a
    busy host (measured: 0.7 ms single-threaded vs 30-60 ms with OpenBLAS threads on 2 loaded cores).
    """
    w = _linear_weights(in_size, out_size)
    nz = w != 0
    first = np.where(nz.any(axis=1), nz.argmax(axis=1), 0)
    last = np.where(nz.any(axis=1), in_size - 1 - nz[:, ::-1].argmax(axis=1), -1)
    k = max(int((last - first).max()) + 1, 1)
    taps = first[:, None] + np.arange(k)[None, :]
    inside = taps <= last[:, None]
    taps = np.minimum(taps, in_size - 1)
    weights = np.where(inside, np.take_along_axis(w, taps, axis=1), 0).astype(np.float32)
    for a in (taps, weights):
        a.setflags(write=False)
    return taps, weights


def _resample(x: np.ndarray, band: tuple[np.ndarray, np.ndarray], axis: int) -> np.ndarray:
    """Applies a banded weight matrix along `axis`: out[o] = sum_j weights[o, j] x[taps[o, j]]."""
    taps, weights = band
    shape = [1] * x.ndim
    shape[axis] = taps.shape[0]
    out = np.zeros(x.shape[:axis % x.ndim] + (taps.shape[0],) + x.shape[axis % x.ndim + 1:], np.float32)
    for j in range(taps.shape[1]):
        out += weights[:, j].reshape(shape) * np.take(x, taps[:, j], axis=axis)
    return out


def resize_with_pad(images: UInt8[np.ndarray, "*t h w c"], height: int, width: int) -> UInt8[np.ndarray, "*t {height} {width} c"]:
    """openpi's `resize_with_pad` for uint8 images (any leading axes): fit, linear resize, round, pad black."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim < 3:
        raise ValueError(f"resize_with_pad: expected uint8[..., H, W, C], got {images.dtype}{list(images.shape)}")
    cur_h, cur_w = images.shape[-3:-1]
    if (cur_h, cur_w) == (height, width):
        return images
    ratio = max(cur_w / width, cur_h / height)
    new_h, new_w = int(cur_h / ratio), int(cur_w / ratio)
    x = images.astype(np.float32)
    # Row pass then column pass, the order jax contracts the spatial dims in.
    if new_h != cur_h:
        x = _resample(x, _band(cur_h, new_h), axis=-3)
    if new_w != cur_w:
        x = _resample(x, _band(cur_w, new_w), axis=-2)
    resized = np.clip(np.round(x), 0, 255).astype(np.uint8)
    top, extra_h = divmod(height - new_h, 2)
    left, extra_w = divmod(width - new_w, 2)
    if (new_h, new_w) == (height, width):
        return resized
    pad = [(0, 0)] * (images.ndim - 3) + [(top, top + extra_h), (left, left + extra_w), (0, 0)]
    return np.pad(resized, pad, constant_values=0)


def to_model_range(images: UInt8[np.ndarray, "*t h w c"]) -> Float[np.ndarray, "*t h w c"]:
    """uint8 [0, 255] -> float32 [-1, 1] (openpi `Observation.from_dict`)."""
    return images.astype(np.float32) / np.float32(255.0) * np.float32(2.0) - np.float32(1.0)
