"""Run checkpoints: orbax `CheckpointManager` (async saves, --save-every, --keep) plus what sits beside them.

    RUN_DIR/config.json                  the resolved TrainConfig (written once the start checks pass)
    RUN_DIR/norm_stats/<task>/norm_stats.json   the dataset's per-task norm stats (openpi's layout)
    RUN_DIR/tokenizer.model              the SentencePiece model the prompts were tokenized with
    RUN_DIR/checkpoints/<step>/state     TrainState: step, trainable parameters, optimizer state, RNG key, EMA
    RUN_DIR/checkpoints/<step>/loader    the loader's iterator state (WindowLoader.state())
    RUN_DIR/checkpoints/<step>/config    the TrainConfig as JSON (what the resume check compares)

orbax writes each step into a temporary directory and renames it when complete, so a run killed at any
moment (even mid-save) leaves only whole checkpoints; `latest_step` sees only those. A checkpoint that
does not read back, or whose shapes / config differ from this run's, is a `CheckpointError` naming the
path and what differs. Nothing here deletes or overwrites a checkpoint other than through `--keep`.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from psr_train.run_files import CHECKPOINTS

from openpi_bridge.checkpoint import settled_reads
from openpi_bridge.errors import ExpectedError


class CheckpointError(ExpectedError, ValueError):
    """A checkpoint that is unreadable or does not belong to this run (the message names the path)."""


def checkpoint_dir(run_dir: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(run_dir).expanduser().resolve() / CHECKPOINTS


def existing_steps(run_dir: str | os.PathLike) -> list[int]:
    """Steps of the complete checkpoints under RUN_DIR (without opening a manager: nothing is created)."""
    root = checkpoint_dir(run_dir)
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir() if p.is_dir() and p.name.isdigit())


class RunCheckpoints:
    """The checkpoint manager of one run directory."""

    def __init__(self, run_dir: str | os.PathLike, *, save_every: int, keep: int, async_save: bool = True):
        self.root = checkpoint_dir(run_dir)
        self.save_every = save_every
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=async_save,
            save_interval_steps=1,  # the training loop decides when (every save_every steps and at the end)
        )
        self.manager = ocp.CheckpointManager(self.root, options=options, item_names=("state", "loader", "config"))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state: Any, loader_state: Mapping[str, Any], config: Mapping[str, Any]) -> None:
        """Starts an async save of `state` (a TrainState of jax.Arrays) at `step`."""
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), loader=ocp.args.JsonSave(dict(loader_state)),
            config=ocp.args.JsonSave(dict(config))))

    def read_config(self, step: int) -> dict[str, Any]:
        path = self.root / str(step)
        try:
            with settled_reads():
                out = self.manager.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
        except Exception as e:  # orbax raises many types for unreadable directories
            raise CheckpointError(f"checkpoint {path} is unreadable (its config): {_short(e)}") from None
        return dict(out["config"])

    def restore(self, step: int, abstract_state: Any) -> tuple[Any, dict[str, Any]]:
        """(state, loader state) of checkpoint `step`; `abstract_state` holds ShapeDtypeStructs with shardings."""
        path = self.root / str(step)
        try:
            # Read with a handler of its own: a fresh manager (a resumed run's) knows no handler for "state" before
            # its first restore, and would give no metadata, so the shape check below would never run.
            with settled_reads():  # a failed read ends only when orbax's other reads have (see settled_reads)
                meta = ocp.StandardCheckpointHandler().metadata(path / "state")
        except Exception as e:
            raise CheckpointError(f"checkpoint {path} is unreadable: {_short(e)}") from None
        if meta is not None:
            diff = _tree_differences(meta, abstract_state)
            if diff:
                raise CheckpointError(f"checkpoint {path} does not fit this run: {'; '.join(diff[:6])}"
                                      + (f" (and {len(diff) - 6} more)" if len(diff) > 6 else ""))
        try:
            with settled_reads():
                out = self.manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract_state), loader=ocp.args.JsonRestore()))
        except Exception as e:
            raise CheckpointError(f"checkpoint {path} is corrupt or unreadable: {_short(e)}") from None
        return out["state"], dict(out["loader"])

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()


def _short(e: Exception) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text[:300]}"


def _path_name(path: tuple) -> str:
    """'opt_state/1/0/mu/a': one spelling for a pytree path, whether a level is a dict key, a dataclass or
    NamedTuple attribute or a sequence index (orbax's metadata stores optax's NamedTuple states as dicts)."""
    def part(k):
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                return str(getattr(k, attr))
        return str(k)
    return "/".join(part(k) for k in path)


def _tree_differences(stored: Any, abstract: Any) -> list[str]:
    """Paths whose shape / dtype differ, or that exist on one side only."""
    def flat(tree):
        out = {}
        for path, leaf in jax.tree_util.tree_leaves_with_path(tree, is_leaf=lambda x: hasattr(x, "shape")):
            if hasattr(leaf, "shape"):
                out[_path_name(path)] = (tuple(leaf.shape), np.dtype(leaf.dtype).name)
        return out

    try:
        a, b = flat(stored), flat(abstract)
    except Exception:  # metadata of an unknown layout: let the restore itself decide
        return []
    out = [f"{p} missing in the checkpoint" for p in sorted(set(b) - set(a))]
    out += [f"{p} unexpected in the checkpoint" for p in sorted(set(a) - set(b))]
    out += [f"{p}: {a[p][0]} {a[p][1]} in the checkpoint, {b[p][0]} {b[p][1]} here"
            for p in sorted(set(a) & set(b)) if a[p] != b[p]]
    return out
