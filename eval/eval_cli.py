"""`psr eval stage1|actions`: the paper's offline evaluations of a trained run or policy on a dataset.

    psr eval stage1  --run STAGE1_RUN_DIR --data DATASET_DIR [--split heldout] [--batches N] --out DIR
    psr eval actions --policy POLICY_DIR --data DATASET_DIR [--split heldout] [--seed 0] [--stride S]
                     [--max-episodes N] --out FILE

`stage1`: per target (F/T, effort, displacement) the masked MSE of the prediction decoder in the
normalized space with the training masks (displacement over the action mask only), the persistence
baseline's MSE on the same windows and the relative reduction 1 - MSE / MSE_persistence
(`offline.evaluate_stage1`), and a linear reference on the same windows and masks: ridge regression from
the same normalized history window to the same targets, one map per task fitted on the train split (its
strength chosen on a validation slice of the train split, never on the evaluated one; `psr_eval.ridge`),
so the table says how much of the future a linear model already predicts. The model is rebuilt from RUN_DIR/config.json with RUN_DIR/psr_params/, the
pi0.5 checkpoint the run names (RUN_DIR/result.json, or --pi05), the run's tokenizer and norm stats.
Windows: every step of every episode of the split, in episode order (--batches N: the first N batches).
Writes DIR/stage1.json

    {"run", "data", "split", "windows", "targets": {"ft": T, "effort": T, "displacement": T},
     "ridge": {"tasks": {task: {"lambda": {target: l}, "chosen_by", "features", "fit_windows",
                                "validation_windows", "validation_episodes"}}, "lambdas": [grid]}, "plots": [...]}
    T = {"mse", "persistence_mse", "relative_reduction", "count", "ridge_mse", "ridge_relative_reduction"}
    (ridge_relative_reduction = 1 - ridge_mse / persistence_mse, the same convention)

and PNGs of predicted vs measured future F/T and joint effort in physical units for a few windows spread
over the split (`plots.plot_stage1_windows`), listed under "plots" (paths relative to DIR).

`actions`: the paper's Table II protocol. Over complete episodes of the split (--max-episodes N: the first
N), one window at every S-th step (t = 0, S, 2S, ... < T; S = --stride, default 1); each window's chunk is
sampled once (flow noise of batch i from fold_in(key(seed), i): two runs agree) and every element of it
that is inside the episode and in the action mask counts once (`offline.evaluate_actions`), in the
normalized action space. The windows are cut with the policy's own normalizer, tokenizer and window config
(`psr_train.policy.load_policy`), so any method's policy is evaluated as it is served. FILE:

    {"policy", "method", "data", "split", "episodes", "windows", "stride", "seed", "num_steps",
     "mse", "l1", "count", "zero_action": R, "hold_state": R, "raw": {"rmse": [J], "count"},
     "delta_action_mask": [bool], "action_space"}          R = {"mse", "l1", "count", "raw": {"rmse", "count"}}

Two references on the same elements: `zero_action`, the all-zero normalized chunk, and `hold_state`, "hold
the current state" (the absolute target s_t at every step, i.e. a delta of 0 for a delta-action policy, on
the channels the dataset's delta mask names, its arm joints; every joint-state channel for a dataset
without a mask; the zero action on the others, the grippers), both in the policy's normalized space. `raw.rmse` is the error per action channel in the robot's own
units, of absolute targets (the policy's normalizer undoes the normalization of both chunks and a
delta-action policy adds the window's joint state back; every step inside the episode counts): what a
closed loop feels, e.g. radians of a joint-position target next to a task's error budget (`psr sim eval
--action-noise`).

Batches have a fixed size (the last one is completed with copies whose masks are all False, so they count
nothing): one compiled program per command.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import pathlib
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from openpi_bridge.errors import ExpectedError
from psr_jax.cli_types import positive_int

STAGE1_FILE = "stage1.json"
PLOT_WINDOWS = 3  # Stage-1 windows drawn


class EvalError(ExpectedError, ValueError):
    """An expected failure of `psr eval` (bad path, not a run / policy, dataset without the split)."""


def _say(msg: str) -> None:
    sys.stderr.write(msg + "\n")
    sys.stderr.flush()


# -------------------------------------------------------------------------------------------------
# Shared: the dataset, fixed-size batches of chosen windows


def _dataset(path: str, split: str):
    from psr_jax.data.rlds import SPLITS, open_dataset

    if split not in SPLITS:
        raise EvalError(f"--split {split!r}: expected one of {list(SPLITS)}")
    return open_dataset(path, (split,), error=EvalError)


def _check_tasks(ds: Any, split: str, tasks: Sequence[str], what: str, limit: int | None = None) -> None:
    entries = ds.entries(split)[:limit]
    foreign = sorted({e["task"] for e in entries} - set(tasks))
    if foreign:
        raise EvalError(f"--data: {split} episodes of tasks {foreign}, but {what} has norm stats for {sorted(tasks)} only")


def _loader(ds: Any, window_config: Any, split: str, normalizer: Any, tokenizer: Callable | None,
            input_masks: Any = None, with_images: bool = True) -> Any:
    from psr_jax.data.loader import LoaderConfig, WindowLoader

    try:
        return WindowLoader(ds, window_config, LoaderConfig(batch_size=1, split=split, shuffle=False, prefetch=0,
                                                            with_images=with_images),
                            normalizer=normalizer, tokenizer=tokenizer, input_masks=input_masks)
    except ExpectedError:
        raise
    except (ValueError, KeyError) as e:
        raise EvalError(f"--data {ds.path}: {' '.join(str(e).split())}") from None


def fixed_batches(loader: Any, rows: Sequence[int], batch_size: int, unmask: Sequence[str]) -> Iterator[dict[str, Any]]:
    """Batches of `batch_size` windows at index `rows` (in that order); the last batch is filled with copies
    of its last window whose boolean masks `unmask` are all False (they count nothing)."""
    with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="psr-eval-windows") as pool:
        for lo in range(0, len(rows), batch_size):
            yield _fixed_batch(list(pool.map(loader.window, [int(r) for r in rows[lo:lo + batch_size]])), batch_size,
                               unmask)


def _fixed_batch(windows: list[Any], batch_size: int, unmask: Sequence[str]) -> dict[str, Any]:
    from psr_jax.data.loader import stack_windows

    pad = batch_size - len(windows)
    if pad:
        filler = dict(windows[-1])
        for key in unmask:
            filler[key] = np.zeros_like(np.asarray(filler[key]), dtype=bool)
        windows = windows + [filler] * pad
    return stack_windows(windows)


# -------------------------------------------------------------------------------------------------
# psr eval stage1


def _read_json(path: pathlib.Path, what: str) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise EvalError(f"{what} {path}: unreadable ({' '.join(str(e).split())})") from None


def stage1_run(run: str, pi05: str | None) -> tuple[Any, pathlib.Path, pathlib.Path]:
    """(TrainConfig, the run directory, the pi0.5 params directory) of a finished Stage-1 run."""
    from psr_train.config import TrainConfig
    from psr_train.run_files import CONFIG, PI05_PARAMS, PSR_PARAMS, RESULT

    root = pathlib.Path(run).expanduser()
    if not root.is_dir():
        raise EvalError(f"--run {run}: no such directory")
    if not (root / CONFIG).is_file():
        raise EvalError(f"--run {run}: not a run directory ({root / CONFIG} is missing; psr train stage1 writes it)")
    try:
        config = TrainConfig.from_dict(_read_json(root / CONFIG, "--run"))
    except (TypeError, ValueError) as e:
        raise EvalError(f"--run {run}: {root / CONFIG}: {' '.join(str(e).split())}") from None
    if config.stage != "stage1":
        raise EvalError(f"--run {run}: a {config.stage} run; psr eval stage1 evaluates a Stage-1 run's decoder")
    if not (root / PSR_PARAMS).is_dir():
        raise EvalError(f"--run {run}: not a finished Stage-1 run ({root / PSR_PARAMS} is missing)")
    if pi05 is None and (root / PI05_PARAMS).is_dir():  # drawn from the preset's pi05_seed (`sim`)
        pi05 = str(root / PI05_PARAMS)
    if pi05 is None:
        result = root / RESULT
        named = _read_json(result, "--run").get("pi05") if result.is_file() else None
        if named is None:
            raise EvalError(f"--run {run}: the run does not name its pi0.5 checkpoint (no 'pi05' in {result}); "
                            f"pass --pi05 OPENPI_PARAMS_DIR")
        pi05 = named
    p = pathlib.Path(pi05).expanduser()
    if not str(pi05).startswith("gs://") and not p.is_dir():
        raise EvalError(f"pi0.5 checkpoint {pi05}: no such directory")
    if (p / "params").is_dir() and not (p / "_METADATA").exists():
        p = p / "params"
    return config, root, p


def _run_normalizer(root: pathlib.Path) -> Any:
    from psr_train.run_files import NORM_STATS

    from openpi_bridge.norm_stats import load_norm_stats
    from psr_jax.data.normalization import TaskNormalizer

    d = root / NORM_STATS
    tasks = sorted(p.name for p in d.iterdir() if p.is_dir()) if d.is_dir() else []
    if not tasks:
        raise EvalError(f"--run {root}: no norm stats in {d}")
    return TaskNormalizer({t: load_norm_stats(d / t) for t in tasks})


def _spread(n: int, first: int) -> list[int]:
    """0..n-1 with `first` evenly spaced indices moved to the front (the plotted windows)."""
    picks = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(first, n))})
    rest = [i for i in range(n) if i not in set(picks)]
    return picks + rest


def _episode_rows(loader: Any) -> list[list[int]]:
    """Window-index rows of each episode of a loader's split (its index lists them episode by episode)."""
    episodes = np.asarray(loader.index)[:, 0]
    return [np.flatnonzero(episodes == e).tolist() for e in range(len(loader.dataset.entries(loader.config.split)))]


def ridge_reference(ds: Any, window_config: Any, normalizer: Any, masks: Any, split: str, rows: Sequence[int],
                    batch_size: int, log: Callable[[str], None] = _say) -> tuple[dict[str, tuple[float, float]], dict]:
    """The ridge reference (`psr_eval.ridge`) of `psr eval stage1`: one map per task fitted on the TRAIN
    split's windows (lambda chosen on a validation slice of it), then scored on `rows` of `split` (the very
    windows and masks the model is scored on; sensor streams only, no images). ({target: (SSE, count)},
    {task: the map's JSON}); an `EvalError` if a task of `rows` has no training episode."""
    from psr_eval import offline, ridge

    from psr_jax.data.rlds import TRAIN

    unmask = ("future_mask", "displacement_mask")
    scored = _loader(ds, window_config, split, normalizer, None, masks, with_images=False)
    train = _loader(ds, window_config, TRAIN, normalizer, None, masks, with_images=False)
    try:
        task_of = [e["task"] for e in ds.entries(split)]
        train_tasks = [e["task"] for e in ds.entries(TRAIN)]
        by_task: dict[str, list[int]] = {}
        for r in rows:
            by_task.setdefault(task_of[int(scored.index[int(r)][0])], []).append(int(r))
        episode_rows = _episode_rows(train)
        maps, sums = {}, None
        for task, task_rows in by_task.items():
            episodes = [e for e, t in enumerate(train_tasks) if t == task]
            if not episodes:
                raise EvalError(f"--data {ds.path}: no {TRAIN} episode of task {task!r} to fit the ridge reference on")
            log(f"psr eval stage1: fitting the ridge reference of {task} on {len(episodes)} {TRAIN} episodes ...")
            try:
                maps[task] = ridge.fit(fixed_batches(train, episode_rows[e], batch_size, unmask) for e in episodes)
            except ValueError as e:
                raise EvalError(f"--data {ds.path}: ridge reference of task {task!r}: {e}") from None
            s = offline.reference_stage1_sums(maps[task].predict, fixed_batches(scored, task_rows, batch_size, unmask))
            sums = s if sums is None else {t: (sums[t][0] + s[t][0], sums[t][1] + s[t][1]) for t in s}
    finally:
        scored.close()
        train.close()
    return sums, {task: m.to_json() for task, m in maps.items()}


def eval_stage1(run: str, data: str, out: str, *, split: str = "heldout", batches: int | None = None,
                pi05: str | None = None, fps: float = 30.0, log: Callable[[str], None] = _say) -> dict[str, Any]:
    import jax
    import jax.numpy as jnp
    from psr_eval import offline, plots
    from psr_eval.ridge import RidgeConfig
    from psr_train.run_files import PSR_PARAMS, TOKENIZER

    from openpi_bridge.checkpoint import CheckpointFormatError, CheckpointMismatchError, load_params
    from openpi_bridge.tokenizer import PaligemmaTokenizer
    from psr_jax import partition
    from psr_jax.data.windowing import WindowConfig
    from psr_jax.psr_vla import PSRVLA

    config, root, pi05_dir = stage1_run(run, pi05)
    ds = _dataset(data, split)
    normalizer = _run_normalizer(root)
    _check_tasks(ds, split, list(normalizer.stats), f"run {root}")
    if not (root / TOKENIZER).is_file():
        raise EvalError(f"--run {run}: {root / TOKENIZER} is missing")
    out_dir = pathlib.Path(out).expanduser()
    if out_dir.exists() and not out_dir.is_dir():
        raise EvalError(f"--out {out}: exists and is not a directory")

    model = PSRVLA(config.model, remat=False)
    abstract = model.abstract_params()
    f32 = jax.ShapeDtypeStruct
    pi05_abstract = {k: jax.tree.map(lambda x: f32(x.shape, jnp.float32), abstract[k]) for k in partition.PI05_KEYS}
    psr_abstract = {k: abstract[k] for k in ("psr_encoder", "psr_decoder")}
    try:
        params = dict(load_params(pi05_dir, pi05_abstract, dtype=jnp.float32))
    except (FileNotFoundError, CheckpointFormatError, CheckpointMismatchError) as e:
        raise EvalError(f"pi0.5 checkpoint {pi05_dir}: {' '.join(str(e).split())}") from None
    try:
        params |= load_params(root / PSR_PARAMS, psr_abstract, dtype=jnp.float32)
    except (FileNotFoundError, CheckpointFormatError, CheckpointMismatchError) as e:
        raise EvalError(f"--run {run}: {' '.join(str(e).split())}") from None

    tokenizer = PaligemmaTokenizer(root / TOKENIZER, max_len=config.pi05.max_token_len)
    window_config = WindowConfig.from_psr(config.psr, image_size=config.pi05.image_resolution)
    masks = {t: ds.input_channel_masks(t) for t in ds.tasks} if config.data.input_channel_masks == "dataset" else None
    loader = _loader(ds, window_config, split, normalizer, tokenizer.tokenize, masks)  # the run's channel config
    b = config.data.batch_size
    try:
        n = loader.num_windows if batches is None else min(loader.num_windows, batches * b)
        rows = _spread(n, PLOT_WINDOWS)
        log(f"psr eval stage1: {n} {split} windows of {len(ds.entries(split))} episodes in batches of {b} "
            f"(compiling the prediction decoder's program first) ...")
        unmask = ("future_mask", "displacement_mask")
        table, kept = offline.evaluate_stage1(model, params, fixed_batches(loader, rows, b, unmask), keep=1)
        task = ds.entries(split)[int(loader.index[rows[0]][0])]["task"]
    finally:
        loader.close()
    ridge_sums, ridge_maps = ridge_reference(ds, window_config, normalizer, masks, split, rows, b, log)
    table = offline.with_reference(table, "ridge", ridge_sums)

    out_dir.mkdir(parents=True, exist_ok=True)
    first_task_rows = [i for i, r in enumerate(rows[:min(PLOT_WINDOWS, n, b)])
                       if ds.entries(split)[int(loader.index[r][0])]["task"] == task]
    examples = [({k: np.asarray(v)[first_task_rows] for k, v in kept[0][0].items() if k in ("future_ft",
                 "future_effort", "future_mask")}, jax.tree.map(lambda x: np.asarray(x)[first_task_rows], kept[0][1]))]
    stats = normalizer.task_stats(task)
    pngs = plots.plot_stage1_windows(out_dir, examples, {"ft": stats["ft"], "joint_effort": stats["joint_effort"]},
                                     fps=fps, max_windows=len(first_task_rows))
    report = {"run": str(root.resolve()), "data": str(pathlib.Path(data).expanduser().resolve()), "split": split,
              "windows": n, "targets": table, "ridge": {"tasks": ridge_maps, "lambdas": list(RidgeConfig().lambdas)},
              "plots": [str(p.relative_to(out_dir)) for p in pngs]}
    (out_dir / STAGE1_FILE).write_text(json.dumps(report, indent=1) + "\n")
    for t, row in table.items():
        log(f"  {t:<13} MSE {row['mse']:.4f}  persistence {row['persistence_mse']:.4f}  "
            f"reduction {row['relative_reduction']:+.3f}  ridge {row['ridge_mse']:.4f} "
            f"(reduction {row['ridge_relative_reduction']:+.3f})  ({row['count']:.0f} elements)")
    log("  (ridge: a linear map from the same history window, fitted on the train split: how much of the "
        "future a linear model already predicts)")
    log(f"psr eval stage1: wrote {out_dir / STAGE1_FILE} and {len(pngs)} plots")
    return report


# -------------------------------------------------------------------------------------------------
# psr eval actions


def action_rows(loader: Any, stride: int, max_episodes: int | None) -> tuple[list[int], int]:
    """Window-index rows at t = 0, S, 2S, ... of each of the first `max_episodes` episodes, and how many
    episodes that is (the loader's index lists every step of every episode, episode by episode)."""
    index = np.asarray(loader.index)
    episodes = sorted(set(index[:, 0].tolist()))
    if max_episodes is not None:
        episodes = episodes[:max_episodes]
    keep = set(episodes)
    rows = [i for i, (e, t) in enumerate(index.tolist()) if e in keep and t % stride == 0]
    return rows, len(episodes)


def raw_state(policy: Any, batch: dict[str, Any]) -> np.ndarray:
    """The raw joint state s_t of each window of a batch, float64[B, J] (its normalized `state` undone)."""
    from openpi_bridge.norm_stats import quantile_unnormalize

    stats = policy.normalizer.task_stats(policy.task)["state"]
    return quantile_unnormalize(np.asarray(batch["state"], np.float64)[:, :stats.num_channels], stats, key="state")


def hold_channels(ds: Any) -> np.ndarray:
    """bool[A_raw]: the channels `hold_state` holds at the current state: those the dataset learns relative
    to it (its delta mask: the sim's arm joints), or, for a dataset without one, every channel with a joint
    state. The others (grippers) keep the zero action: a gripper's command is not its state (the sim's
    closed-grip command 0 against the held plug's ~12 mm opening), and their stats are often degenerate."""
    mask = np.asarray(ds.delta_action_mask, bool)
    return mask if mask.any() else np.arange(ds.spec.action_dim) < ds.spec.joint_dim


def hold_state(policy: Any, batch: dict[str, Any], hold: np.ndarray) -> np.ndarray:
    """"Hold the current state" as a normalized chunk [B, k, A] in the policy's space: the absolute target
    s_t at every step on the `hold` channels (a delta of 0 where the policy predicts deltas), the normalized
    zero (the zero action) on the others."""
    from openpi_bridge.norm_stats import quantile_normalize
    from psr_jax.data.delta_actions import to_delta

    pred_shape = np.shape(batch["actions"])
    s = raw_state(policy, batch)
    stats = policy.action_stats
    n = stats.num_channels
    absolute = np.zeros((pred_shape[0], pred_shape[1], n))
    absolute[..., : min(n, s.shape[1])] = s[:, None, :n]
    normalized = quantile_normalize(to_delta(absolute, s, policy.delta_action_mask), stats, key="actions")
    out = np.zeros(pred_shape)
    out[..., :n] = np.where(hold[:n], normalized, 0.0)
    return out


def eval_actions(policy_dir: str, data: str, out: str, *, split: str = "heldout", seed: int = 0, stride: int = 1,
                 max_episodes: int | None = None, batch_size: int = 8, num_steps: int | None = None,
                 log: Callable[[str], None] = _say) -> dict[str, Any]:
    from psr_eval import offline
    from psr_train.policy import PolicyFormatError, load_policy, method_name, read_policy_manifest

    p = pathlib.Path(policy_dir).expanduser()
    if not p.is_dir():
        raise EvalError(f"--policy {policy_dir}: no such directory")
    try:
        manifest = read_policy_manifest(p)
    except FileNotFoundError as e:
        raise EvalError(f"--policy {policy_dir}: {' '.join(str(e).split())}") from None
    except PolicyFormatError:
        raise
    ds = _dataset(data, split)
    _check_tasks(ds, split, [manifest["task"]], f"policy {p}", max_episodes)
    out_file = pathlib.Path(out).expanduser()
    if out_file.is_dir():
        raise EvalError(f"--out {out}: is a directory (expected a JSON file path)")

    policy = load_policy(p)
    steps = int(manifest["num_steps"]) if num_steps is None else num_steps
    loader = _loader(ds, policy.window_config, split, policy.normalizer, policy.tokenizer,
                     {policy.task: policy.input_masks})
    hold = hold_channels(ds)
    try:
        rows, episodes = action_rows(loader, stride, max_episodes)
        log(f"psr eval actions: {method_name(policy.model)} policy, {len(rows)} windows of {episodes} {split} "
            f"episodes (stride {stride}) in batches of {batch_size}, {steps} flow steps, seed {seed} "
            f"(compiling the sampler first) ...")
        res = offline.evaluate_actions(policy.model, policy.params,
                                       fixed_batches(loader, rows, batch_size, ("action_pad_mask",)),
                                       seed=seed, num_steps=steps, to_raw=lambda a, b: policy.to_raw(a, raw_state(policy, b)),
                                       references={"hold_state": lambda b: hold_state(policy, b, hold)})
    finally:
        loader.close()
    report = {"policy": str(p.resolve()), "method": method_name(policy.model),
              "data": str(pathlib.Path(data).expanduser().resolve()), "split": split, "episodes": episodes,
              "windows": len(rows), "stride": stride, "seed": seed, "num_steps": steps, **res["model"],
              "zero_action": res["zero_action"], "hold_state": res["hold_state"], "raw": res["raw"],
              "delta_action_mask": policy.delta_action_mask.tolist(), "action_space": policy.action_space}
    out_file.parent.mkdir(parents=True, exist_ok=True)
    out_file.write_text(json.dumps(report, indent=1) + "\n")
    log(f"psr eval actions: MSE {report['mse']:.5f}  L1 {report['l1']:.5f} over {report['count']:.0f} elements "
        f"(zero action MSE {report['zero_action']['mse']:.5f}, hold state {report['hold_state']['mse']:.5f}); "
        f"wrote {out_file}")
    return report


# -------------------------------------------------------------------------------------------------
# CLI


def _stage1_main(args: argparse.Namespace) -> int:
    eval_stage1(args.run, args.data, args.out, split=args.split, batches=args.batches, pi05=args.pi05, fps=args.fps)
    return 0


def _actions_main(args: argparse.Namespace) -> int:
    eval_actions(args.policy, args.data, args.out, split=args.split, seed=args.seed, stride=args.stride,
                 max_episodes=args.max_episodes, batch_size=args.batch_size, num_steps=args.num_steps)
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("eval", help="offline evaluation: Stage-1 forecasts vs persistence, action error",
                              description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="eval_command", required=True)
    s = sub.add_parser("stage1", help="a Stage-1 run's F/T, effort and displacement MSE against persistence")
    s.add_argument("--run", required=True, help="a finished psr train stage1 run directory")
    s.add_argument("--data", required=True, help="dataset directory")
    s.add_argument("--split", default="heldout", help="split to evaluate (default heldout)")
    s.add_argument("--batches", type=positive_int, default=None, help="evaluate only the first N batches")
    s.add_argument("--pi05", default=None, help="pi0.5 params directory (default: the one the run names)")
    s.add_argument("--fps", type=float, default=30.0, help="control rate for the plots' time axis (default 30)")
    s.add_argument("--out", required=True, help="output directory (stage1.json and PNGs)")
    s.set_defaults(func=_stage1_main)
    a = sub.add_parser("actions", help="a policy's action MSE / L1 over complete episodes (Table II)")
    a.add_argument("--policy", required=True, help="a policy directory (RUN_DIR/policy of psr train stage2)")
    a.add_argument("--data", required=True, help="dataset directory")
    a.add_argument("--split", default="heldout", help="split to evaluate (default heldout)")
    a.add_argument("--seed", type=int, default=0, help="flow-noise seed (default 0)")
    a.add_argument("--stride", type=positive_int, default=1, help="one window every S steps (default 1)")
    a.add_argument("--max-episodes", type=positive_int, default=None, help="only the first N episodes")
    a.add_argument("--batch-size", type=positive_int, default=8, help="windows per model call (default 8)")
    a.add_argument("--num-steps", type=positive_int, default=None, help="flow steps (default: the policy's)")
    a.add_argument("--out", required=True, help="output JSON file")
    a.set_defaults(func=_actions_main)

