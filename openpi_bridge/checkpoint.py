"""openpi parameter checkpoints: load, validate and save ``<ckpt>/params`` directories.

On-disk layout (what openpi releases and what ``openpi.models.model.restore_params`` reads): an orbax
``PyTreeCheckpointer`` directory (OCDBT + zarr, written by orbax 0.11 in openpi, readable by 0.12) whose
single item is ``{"params": pure_dict}``; ``pure_dict`` is the nested dict of parameter arrays, e.g.
``PaliGemma/llm/layers/attn/q_einsum/w`` (float32 or, in released pi0.5 checkpoints, bfloat16). Checkpoints
written by openpi's training ``save_state`` hold an ``nnx.State`` instead, so every path ends in ``value``;
openpi strips that suffix when *all* paths carry it, and so do we.

Paths in this module are ``/``-joined dict keys (``"PaliGemma/img/embedding/kernel"``), the notation of
openpi's ``traverse_util.flatten_dict(sep="/")``; trees are returned as plain nested dicts.

What ``restore_params`` does (and therefore what :func:`save_params` must satisfy): read the checkpoint's
metadata, take ``metadata["params"]`` as the restore target, restore every leaf with one
``ArrayRestoreArgs(sharding, restore_type, dtype)``, take ``["params"]`` and strip a trailing ``value``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import pathlib
import re
import weakref
from collections.abc import Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

from openpi_bridge.errors import ExpectedError

PARAMS_ITEM = "params"  # the item name openpi writes and reads
_NNX_VALUE_KEY = "value"  # the key nnx.State appends to every leaf path

Path = str | os.PathLike
FlatMeta = dict[str, tuple[tuple[int, ...], np.dtype]]


class CheckpointMismatchError(ExpectedError, ValueError):
    """The checkpoint's tree differs from the expected one; lists every offending path at once."""

    def __init__(
        self,
        path: str,
        *,
        missing: list[str],
        unexpected: list[str],
        mismatched: list[tuple[str, str, str]],
    ) -> None:
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched
        lines = [
            f"checkpoint {path} does not match the expected parameter tree "
            f"({len(missing)} missing, {len(unexpected)} unexpected, {len(mismatched)} mismatched):"
        ]
        lines += [f"  missing in checkpoint: {p}" for p in missing]
        lines += [f"  unexpected in checkpoint: {p}" for p in unexpected]
        lines += [f"  {p}: expected {want}, checkpoint has {got}" for p, want, got in mismatched]
        super().__init__("\n".join(lines))


class CheckpointFormatError(ExpectedError, ValueError):
    """The directory is not a readable openpi ``params`` checkpoint (truncated, corrupt or wrong layout)."""


# ----------------------------------------------------------------------------------------------------------
# paths and trees


def _key_name(key: Any) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(key, attr):
            return str(getattr(key, attr))
    return str(key)


def flatten_params(tree: Any) -> dict[str, Any]:
    """``{"a/b/c": leaf}`` for any pytree of arrays (nested dicts, FrozenDicts, nnx pure dicts)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {"/".join(_key_name(k) for k in keys): leaf for keys, leaf in leaves}


def unflatten_params(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`flatten_params` into plain nested dicts."""
    out: dict[str, Any] = {}
    for path, leaf in flat.items():
        *parents, name = path.split("/")
        node = out
        for p in parents:
            node = node.setdefault(p, {})
        node[name] = leaf
    return out


def _strip_value_suffix(paths: list[str]) -> dict[str, str]:
    """{stored path: public path}: drop nnx's trailing ``/value`` iff every path has it (as openpi does)."""
    suffix = "/" + _NNX_VALUE_KEY
    if paths and all(p.endswith(suffix) for p in paths):
        return {p: p[: -len(suffix)] for p in paths}
    return {p: p for p in paths}


def _resolve(path: Path) -> epath.Path:
    """An absolute ``epath.Path`` (orbax silently yields no metadata for relative paths)."""
    text = os.fspath(path)
    if text.startswith("gs://"):
        try:
            import fsspec  # noqa: F401
            import gcsfs  # noqa: F401
        except ImportError as e:
            raise ImportError(
                f"reading or writing {text} needs fsspec and gcsfs, which are not installed: "
                "pip install 'psr-jax[gcs]' (or download the checkpoint and pass a local path)"
            ) from e
        return epath.Path(text)
    return epath.Path(pathlib.Path(text).expanduser().resolve())


# ----------------------------------------------------------------------------------------------------------
# metadata


def _check_layout(path: epath.Path) -> None:
    """Cheap structural checks before orbax opens the directory.

    orbax answers a damaged OCDBT directory with ``None`` metadata (and a burst of asyncio tracebacks from
    its reader threads), so the common truncations are named here first: an unparsable ``_METADATA``, and an
    OCDBT checkpoint (``d/`` or ``ocdbt.process_*/`` present) without its root ``manifest.ocdbt`` or ``d/``.
    """
    try:
        json.loads((path / "_METADATA").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointFormatError(
            f"{path} is truncated or corrupt: _METADATA is not valid JSON ({e})"
        ) from e
    is_ocdbt = (
        (path / "d").exists() or (path / "manifest.ocdbt").exists() or any(path.glob("ocdbt.process_*"))
    )
    if is_ocdbt:
        for name in ("manifest.ocdbt", "d"):
            if not (path / name).exists():
                raise CheckpointFormatError(f"{path} is truncated: its OCDBT {name} is missing")


# Seconds a failed read waits for its other pending tensorstore reads before closing the loop.
_SETTLE_TIMEOUT_S = 120.0


class _SettlingLoop(asyncio.SelectorEventLoop):
    """orbax runs each read on a fresh event loop (`asyncio_utils.run_sync`) and gathers one future per
    array; when one read fails, `gather` raises at once and orbax closes the loop while the other reads are
    still in flight. Their tensorstore callbacks then fire on the closed loop ("RuntimeError: Event loop is
    closed") or their exceptions are never retrieved ("Future exception was never retrieved", logged when
    the future is collected, at interpreter exit), at a moment that depends on thread timing: the one
    error we raise comes out buried, or not, by chance. This loop tracks every future and task made on it
    and, when closed, first runs until they are all done (or `_SETTLE_TIMEOUT_S` passes, then cancels the
    rest) and retrieves their exceptions, so a failed read ends deterministically and quietly."""

    def __init__(self) -> None:
        super().__init__()
        self._made: weakref.WeakSet[asyncio.Future] = weakref.WeakSet()

    def create_future(self) -> asyncio.Future:
        future = super().create_future()
        self._made.add(future)
        return future

    def create_task(self, coro: Any, **kwargs: Any) -> asyncio.Task:
        task = super().create_task(coro, **kwargs)
        self._made.add(task)
        return task

    def close(self) -> None:
        if not self.is_closed() and not self.is_running():
            pending = [f for f in list(self._made) if not f.done()]
            if pending:
                self.run_until_complete(asyncio.wait(pending, timeout=_SETTLE_TIMEOUT_S))
            for future in list(self._made):
                if not future.done():
                    future.cancel()
            if any(not f.done() for f in list(self._made)):  # let the cancellations run
                self.run_until_complete(asyncio.sleep(0))
            for future in list(self._made):
                if future.done() and not future.cancelled():
                    future.exception()  # marks it retrieved
        super().close()


class _SettlingPolicy(asyncio.DefaultEventLoopPolicy):
    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        return _SettlingLoop()


@contextlib.contextmanager
def settled_reads() -> Iterator[None]:
    """orbax reads inside this block run on `_SettlingLoop`s (the previous loop policy is restored after).

    For every read that may meet a damaged directory: pi0.5 checkpoints here, and the training run's own
    checkpoints (`psr_train.checkpoints`), whose failed reads leave orbax's other reads in flight alike."""
    previous = asyncio.get_event_loop_policy()
    asyncio.set_event_loop_policy(_SettlingPolicy())
    try:
        yield
    finally:
        asyncio.set_event_loop_policy(previous)


def _item_metadata(path: epath.Path) -> Any:
    """The tree metadata of the ``params`` item; clear errors for every way a directory can be unreadable."""
    if not path.exists():
        raise FileNotFoundError(f"checkpoint directory not found: {path}")
    if not path.is_dir():
        raise CheckpointFormatError(f"{path} is a file, expected an orbax checkpoint directory")
    if not (path / "_METADATA").exists():
        hint = ""
        if (path / PARAMS_ITEM / "_METADATA").exists():
            hint = f" (it holds {path / PARAMS_ITEM}: pass that, openpi's <ckpt>/params directory)"
        raise CheckpointFormatError(
            f"{path} is truncated or not an orbax checkpoint: _METADATA is missing{hint}"
        )
    _check_layout(path)
    try:
        with settled_reads(), ocp.PyTreeCheckpointer() as ckptr:
            metadata = ckptr.metadata(path)
    except Exception as e:  # orbax raises many types for unreadable directories
        raise CheckpointFormatError(f"{path}: cannot read the checkpoint metadata: {e}") from e
    tree = getattr(metadata, "item_metadata", metadata)
    if tree is None:
        raise CheckpointFormatError(
            f"{path} is truncated or corrupt: orbax finds no readable tree metadata "
            "(check _METADATA, manifest.ocdbt and d/)"
        )
    # orbax 0.12 returns a mapping-like _TreeMetadataImpl (not a Mapping), 0.11 a plain dict.
    items = list(tree.keys()) if hasattr(tree, "keys") else None
    if items is None or PARAMS_ITEM not in items:
        raise CheckpointFormatError(
            f"{path}: the checkpoint has no {PARAMS_ITEM!r} item (found {items or type(tree).__name__}); "
            f'openpi params checkpoints hold {{"{PARAMS_ITEM}": params}}'
        )
    return tree[PARAMS_ITEM]


def _flat_metadata(path: epath.Path) -> tuple[Any, dict[str, str], FlatMeta]:
    """(params metadata tree, {stored path: public path}, {public path: (shape, dtype)})."""
    tree = _item_metadata(path)
    flat = flatten_params(tree)
    if not flat:
        raise CheckpointFormatError(f"{path}: the {PARAMS_ITEM!r} item holds no arrays")
    rename = _strip_value_suffix(list(flat))
    meta = {}
    for stored, leaf in flat.items():
        shape, dtype = getattr(leaf, "shape", None), getattr(leaf, "dtype", None)
        if shape is None or dtype is None:
            raise CheckpointFormatError(
                f"{path}: leaf {stored} has no array metadata (got {type(leaf).__name__})"
            )
        meta[rename[stored]] = (tuple(int(d) for d in shape), np.dtype(dtype))
    return tree, rename, meta


def read_param_metadata(path: Path) -> FlatMeta:
    """``{path: (shape, dtype)}`` of every parameter in a ``params`` checkpoint, without loading arrays.

    nnx's trailing ``value`` keys are stripped, as :func:`load_params` does.
    """
    return _flat_metadata(_resolve(path))[2]


# ----------------------------------------------------------------------------------------------------------
# validation


def _is_float(dtype: Any) -> bool:
    return bool(jnp.issubdtype(dtype, jnp.floating))


def _target_dtype(stored: np.dtype, dtype: np.dtype | None) -> np.dtype:
    """``dtype`` casts floating-point leaves only; other leaves keep their stored dtype."""
    return dtype if dtype is not None and _is_float(stored) else stored


def _fmt(shape: tuple[int, ...], dtype: Any) -> str:
    return f"shape {tuple(shape)} {np.dtype(dtype).name}"


def _validate(path: str, meta: FlatMeta, abstract_params: Any, dtype: np.dtype | None) -> None:
    expected = flatten_params(abstract_params)
    missing = sorted(set(expected) - set(meta))
    unexpected = sorted(set(meta) - set(expected))
    mismatched = []
    for p in sorted(set(expected) & set(meta)):
        want = expected[p]
        want_shape = tuple(int(d) for d in want.shape)
        want_dtype = np.dtype(want.dtype)
        shape, stored = meta[p]
        got_dtype = _target_dtype(stored, dtype)
        if shape != want_shape or got_dtype != want_dtype:
            got = _fmt(shape, stored)
            if got_dtype != stored:
                got += f" (cast to {got_dtype.name})"
            elif got_dtype != want_dtype and _is_float(stored) and _is_float(want_dtype):
                got += f" (pass dtype={want_dtype.name!r} to cast)"
            mismatched.append((p, _fmt(want_shape, want_dtype), got))
    if missing or unexpected or mismatched:
        raise CheckpointMismatchError(path, missing=missing, unexpected=unexpected, mismatched=mismatched)


def _sharding_for(shardings: Any, public_paths: list[str], path: str) -> dict[str, jax.sharding.Sharding]:
    if isinstance(shardings, jax.sharding.Sharding):
        return dict.fromkeys(public_paths, shardings)
    flat = flatten_params(shardings)
    missing = sorted(set(public_paths) - set(flat))
    if missing:
        raise ValueError(f"shardings has no entry for {len(missing)} parameters of {path}: {missing}")
    bad = sorted(p for p in public_paths if not isinstance(flat[p], jax.sharding.Sharding))
    if bad:
        raise TypeError(f"shardings must hold jax.sharding.Sharding leaves; not so at {bad}")
    return {p: flat[p] for p in public_paths}


# ----------------------------------------------------------------------------------------------------------
# load / save

_ERROR_PARAM = re.compile(r'Error reading "([^"/]+)')


def _restore_error(path: epath.Path, error: Exception) -> CheckpointFormatError:
    """Name the parameter whose data could not be read (orbax stores them under dotted names)."""
    match = _ERROR_PARAM.search(str(error))
    what = ""
    if match:
        name = match.group(1)
        if name.startswith(PARAMS_ITEM + "."):
            name = name[len(PARAMS_ITEM) + 1 :]
        what = f" (parameter {name.replace('.', '/')})"
    return CheckpointFormatError(
        f"{path} is truncated or corrupt: reading its arrays failed{what}: {type(error).__name__}: {error}"
    )


def load_params(
    path: Path,
    abstract_params: Any = None,
    *,
    dtype: Any = None,
    shardings: Any = None,
) -> dict[str, Any]:
    """Load an openpi ``params`` checkpoint as a nested dict (nnx ``value`` suffixes stripped).

    Args:
      path: the ``<ckpt>/params`` directory (local, or ``gs://`` when fsspec and gcsfs are installed).
      abstract_params: optional pytree of ``jax.ShapeDtypeStruct`` (e.g. ``jax.eval_shape`` of the model's
        init). The checkpoint is checked against it *before* any array is read; every missing, unexpected,
        mis-shaped and wrong-dtype path is reported in one :class:`CheckpointMismatchError`. The dtype
        compared is the one loaded, i.e. after the ``dtype`` cast.
      dtype: cast every floating-point leaf to this dtype while reading (e.g. bf16 checkpoint -> float32).
      shardings: ``None`` gives numpy arrays; a ``jax.sharding.Sharding`` (for every leaf) or a pytree of
        them (same paths as the parameters) gives ``jax.Array`` s laid out accordingly, each host reading
        only its shards.

    Raises:
      FileNotFoundError: no such directory.
      CheckpointFormatError: the directory is truncated, corrupt or not a ``params`` checkpoint.
      CheckpointMismatchError: the tree differs from ``abstract_params``.
    """
    root = _resolve(path)
    dtype = None if dtype is None else np.dtype(dtype)
    tree, rename, meta = _flat_metadata(root)
    if abstract_params is not None:
        _validate(str(root), meta, abstract_params, dtype)

    flat_tree = flatten_params(tree)
    if shardings is None:
        item_flat = dict(flat_tree)
        args_flat = {
            stored: ocp.ArrayRestoreArgs(
                restore_type=np.ndarray, dtype=_target_dtype(meta[rename[stored]][1], dtype)
            )
            for stored in flat_tree
        }
    else:
        by_path = _sharding_for(shardings, list(meta), str(root))
        item_flat, args_flat = {}, {}
        for stored in flat_tree:
            shape, stored_dtype = meta[rename[stored]]
            target = _target_dtype(stored_dtype, dtype)
            sharding = by_path[rename[stored]]
            item_flat[stored] = jax.ShapeDtypeStruct(shape, target, sharding=sharding)
            args_flat[stored] = ocp.ArrayRestoreArgs(
                restore_type=jax.Array, sharding=sharding, global_shape=shape, dtype=target
            )
    item = {PARAMS_ITEM: unflatten_params(item_flat)}
    restore_args = {PARAMS_ITEM: unflatten_params(args_flat)}
    try:
        with settled_reads(), ocp.PyTreeCheckpointer() as ckptr:
            restored = ckptr.restore(root, args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args))
    except Exception as e:  # tensorstore/orbax report unreadable data with ValueError, OSError, ...
        raise _restore_error(root, e) from e
    loaded = flatten_params(restored[PARAMS_ITEM])
    out = {}
    for stored, public in rename.items():
        if stored not in loaded:
            raise CheckpointFormatError(f"{root}: restoring returned no array for {public}")
        out[public] = loaded[stored]
    return unflatten_params(out)


def save_params(path: Path, params: Any, *, overwrite: bool = False) -> None:
    """Write ``params`` (a pytree of arrays) as an openpi ``params`` checkpoint at ``path``.

    The layout is the one openpi releases: ``PyTreeCheckpointer`` with item ``{"params": pure_dict}``,
    leaves stored as ``jax.Array`` in their own dtype, no nnx ``value`` suffixes. openpi's
    ``restore_params`` reads it. orbax writes into a temporary directory and renames it when complete, so an
    interrupted save leaves no half checkpoint under ``path``. On several hosts every process must call it.
    """
    root = _resolve(path)
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; pass overwrite=True to replace it")
    flat = flatten_params(params)
    if not flat:
        raise ValueError("save_params: params holds no arrays")
    arrays = {}
    for p, leaf in flat.items():
        if not hasattr(leaf, "shape") or not hasattr(leaf, "dtype"):
            raise TypeError(f"save_params: {p} is a {type(leaf).__name__}, expected an array")
        # Numpy leaves would be stored as value_type "np.ndarray"; openpi's checkpoints store jax.Arrays.
        arrays[p] = leaf if isinstance(leaf, jax.Array) else jnp.asarray(leaf)
        if arrays[p].dtype != leaf.dtype:  # e.g. float64 with jax_enable_x64 off
            raise TypeError(
                f"save_params: {p} has dtype {np.dtype(leaf.dtype).name}, which jax stores as "
                f"{arrays[p].dtype.name}; cast it explicitly first"
            )
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(root, args=ocp.args.PyTreeSave({PARAMS_ITEM: unflatten_params(arrays)}), force=overwrite)
