"""Boundary checks: validate an array's shape and dtype before anything is traced, naming the key.

    check_array("ft_history", x, {"B": 2, "h": 12, "C_ft": 12}, "float")
    # ValueError: ft_history: expected float[B=2, h=12, C_ft=12], got float32[2, 12, 6]

A dimension given as None matches any size (it is shown by its name only). Checks run at trace time on
shapes and dtypes only, so they cost nothing in a compiled function.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import jax.numpy as jnp
import numpy as np

Kind = Literal["float", "bool", "int"]
_KIND_TEST = {
    "float": lambda dt: jnp.issubdtype(dt, jnp.floating),
    "bool": lambda dt: dt == jnp.bool_,
    "int": lambda dt: jnp.issubdtype(dt, jnp.integer),
}


def _fmt_expected(dims: Mapping[str, int | None], kind: str) -> str:
    parts = [name if size is None else f"{name}={size}" for name, size in dims.items()]
    return f"{kind}[{', '.join(parts)}]"


def check_array(key: str, x: Any, dims: Mapping[str, int | None], kind: Kind) -> None:
    """Raise ValueError naming `key`, expected and actual shape/dtype, if `x` does not match."""
    shape = getattr(x, "shape", None)
    dtype = getattr(x, "dtype", None)
    if shape is None or dtype is None:
        raise ValueError(f"{key}: expected an array {_fmt_expected(dims, kind)}, got {type(x).__name__}")
    ok = len(shape) == len(dims) and all(s is None or s == a for s, a in zip(dims.values(), shape, strict=False))
    ok = ok and _KIND_TEST[kind](np.dtype(dtype))
    if not ok:
        actual = f"{np.dtype(dtype).name}[{', '.join(str(a) for a in shape)}]"
        raise ValueError(f"{key}: expected {_fmt_expected(dims, kind)}, got {actual}")
