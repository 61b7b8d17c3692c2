"""`psr train stage1|stage2`: the two training programs of the paper (Sec. III-D, IV-A), sharded and resumable.

    psr train stage1 --preset P --data DATASET_DIR --pi05 OPENPI_PARAMS_DIR --out RUN_DIR [--steps N] [--set K=V ...]
    psr train stage2 --preset P --data DATASET_DIR --pi05 OPENPI_PARAMS_DIR --init STAGE1_RUN_DIR|none --out RUN_DIR
                     [--method pi05|forcevla|forcevla2|psr_vla]

Stage 1 trains the PSR encoder and the prediction decoder on Eq. (1) with pi0.5 frozen (it only supplies
image tokens); at the end RUN_DIR/psr_params/ holds the trained encoder + decoder, which Stage 2's
`--init` reads. Stage 2 trains pi0.5, the encoder and the injections on the flow-matching loss (the
decoder is never loaded; `--init none` starts from a fresh encoder: the paper's "w/o Stage-1
pretraining") and leaves RUN_DIR/policy/ (`psr sim eval --policy RUN_DIR/policy`). `--method` trains one of
the paper's baselines instead (`psr_jax.methods`: pi05, forcevla, forcevla2) on the same batches and by
the same loop; they have no PSR encoder, so their `--init` is omitted or `none`.

A run directory that holds checkpoints resumes from the latest one (same config, or an error naming the
fields that differ); one killed before its first checkpoint starts over; `--fresh` discards an old run.
Every check (paths, dataset keys and channels, config, checkpoint) runs before anything in RUN_DIR is
written. Multi-host: `--coordinator HOST:PORT --num-processes N --process-id I` (or JAX's environment
variables) call `jax.distributed.initialize` before any device is touched, and `--distributed auto` calls it
with no arguments (JAX detects SLURM, a TPU pod slice, Open MPI, Kubernetes); every process reads only its
rows of each global batch and the step sees one global array. SIGTERM (preemption) checkpoints the step in
flight and exits 143; the same command resumes there (`loop.py`). `psr plan` compiles the same step for a
target without its devices (`plan.py`).

The names inside RUN_DIR: `run_files.py`. `train()` lists the program's phases (resolve the run, the mesh
and the run directory, the parameters, the data, restore or initialize the state, compile, the loop in
`loop.py`, finish).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import shutil
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

from psr_train import config as cfg_lib
from psr_train.config import STAGES, TrainConfig
from psr_train.run_files import CONFIG, NORM_STATS, POLICY, PSR_PARAMS, RESULT, TOKENIZER

from openpi_bridge.errors import ExpectedError
from psr_jax.cli_types import nonnegative_int, positive_int

STAGE_TITLE = {"stage1": "Stage-1", "stage2": "Stage-2"}
PREEMPTED_EXIT = 143  # a run stopped by SIGTERM after checkpointing (128 + 15, the shell's code for SIGTERM)


class TrainError(ExpectedError, ValueError):
    """An expected failure (bad path, bad dataset, mismatched config or checkpoint): one line, exit 2."""


@dataclasses.dataclass(frozen=True)
class RunPaths:
    data: pathlib.Path
    pi05: pathlib.Path | None  # None: Stage 1's or a seed's pi0.5 (psr_train.pi05_source)
    out: pathlib.Path
    init: pathlib.Path | None = None  # Stage 2: a Stage-1 run directory (None: a fresh encoder)


# -------------------------------------------------------------------------------------------------
# Start-up checks (nothing written)


def _resolve_pi05(path: str | None, config: TrainConfig, preset_name: str) -> pathlib.Path | None:
    if path is None:
        if cfg_lib.requires_checkpoint(preset_name, config):
            raise TrainError(f"--pi05 is required with --preset {preset_name} (an openpi checkpoint's params/ directory)")
        if config.pi05_seed is not None:
            return None  # the --init run's or a seed's pi0.5 (psr_train.pi05_source)
        return cfg_lib.EMBEDDED_PI05 / "params"
    p = pathlib.Path(path).expanduser()
    if str(path).startswith("gs://"):
        return p
    if not p.exists():
        raise TrainError(f"--pi05 {path}: no such directory")
    if (p / "params").is_dir() and not (p / "_METADATA").exists():
        p = p / "params"  # an openpi checkpoint step directory: its params/ part
    return p.resolve()


def _check_dataset(path: pathlib.Path, config: TrainConfig):
    from psr_jax.data.rlds import HELDOUT, TRAIN, open_dataset

    ds = open_dataset(path, (TRAIN, HELDOUT), error=TrainError)
    first = ds.sensor_episode(TRAIN, 0)
    want = {"ft": config.psr.ft_channels, "joint_effort": config.psr.effort_channels}
    key = {"ft": "psr.ft_channels", "joint_effort": "psr.effort_channels"}
    for field, n in want.items():
        x = getattr(first, field, None)
        if x is None:
            raise TrainError(f"--data {path}: episodes lack {field!r} (PSR-VLA needs ft, joint_state, joint_effort)")
        # Fewer channels than the model's are padded and masked (ft_mask / effort_mask: the encoder and the
        # Stage-1 loss ignore them bit for bit; a stream the dataset lacks is all masked); more is an error.
        if x.shape[1] > n:
            raise TrainError(f"--data {path}: {field} has {x.shape[1]} channels, more than the config's {n} "
                             f"(--set {key[field]}={x.shape[1]})")
    # A camera the dataset does not have is masked in every window (pi0.5's image mask); none at all is an error.
    present = [c for c in config.pi05.image_keys if c in ds.spec.cameras]
    if not present:
        raise TrainError(f"--data {path}: episodes have none of the model's cameras {list(config.pi05.image_keys)} "
                         f"(have {list(ds.spec.cameras)})")
    return ds


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())[:400] or type(e).__name__


def run_state(out: pathlib.Path, fresh: bool) -> str:
    """What RUN_DIR holds, so what the run does: 'new' (nothing there), 'fresh' (--fresh: emptied first),
    'resume' (it holds a checkpoint: from the latest), 'restart' (a run directory with no checkpoint yet:
    from step 0); an error for a file, and (without --fresh) for a directory that is not a run's."""
    from psr_train.checkpoints import existing_steps

    if not out.exists():
        return "new"
    if not out.is_dir():
        raise TrainError(f"--out {out} exists and is not a directory")
    if fresh:
        return "fresh"
    if existing_steps(out):
        return "resume"
    entries = [p.name for p in out.iterdir()]
    if entries and not (out / CONFIG).exists():
        raise TrainError(f"--out {out} exists and is not a run directory (holds {sorted(entries)[:5]}); "
                         f"choose another --out or pass --fresh to replace it")
    return "restart"


# -------------------------------------------------------------------------------------------------
# The program: train() and its phases, in the order it runs them


def _distributed(args: argparse.Namespace) -> None:
    """jax.distributed.initialize from the flags (or, with none given, JAX's own environment variables);
    `--distributed auto`: with no arguments, so JAX detects the cluster itself (SLURM, a TPU pod slice,
    Open MPI, Kubernetes) and fills in whatever flag is not given."""
    import jax

    if getattr(args, "distributed", None) == "auto":
        _distributed_auto(args)
        return
    env = os.environ
    coord = args.coordinator or env.get("JAX_COORDINATOR_ADDRESS")
    num = args.num_processes if args.num_processes is not None else env.get("JAX_NUM_PROCESSES")
    pid = args.process_id if args.process_id is not None else env.get("JAX_PROCESS_ID")
    if coord is None and num is None and pid is None:
        return
    if coord is None or num is None or pid is None:
        raise TrainError("multi-host: give --coordinator HOST:PORT, --num-processes N and --process-id I together "
                         "(or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    jax.distributed.initialize(coordinator_address=coord, num_processes=int(num), process_id=int(pid))


# The environments jax.distributed.initialize() detects by itself (jax._src.clusters), by the variables each
# sets: what the one-line error names when none is found.
CLUSTER_ENVIRONMENTS = ("SLURM (SLURM_JOB_ID, SLURM_STEP_NODELIST, SLURM_NTASKS, SLURM_PROCID, SLURM_LOCALID)",
                        "a Cloud TPU VM pod slice (its metadata server)", "Open MPI's mpirun (OMPI_MCA_orte_hnp_uri)",
                        "Kubernetes (a JobSet / indexed Job)")


def _distributed_auto(args: argparse.Namespace) -> None:
    """`--distributed auto`: jax.distributed.initialize() without arguments (explicit flags still win)."""
    import jax

    env = os.environ
    given = (("coordinator_address", args.coordinator, "JAX_COORDINATOR_ADDRESS"),
             ("num_processes", args.num_processes, "JAX_NUM_PROCESSES"), ("process_id", args.process_id, "JAX_PROCESS_ID"))
    kwargs = {k: (v if v is not None else env[var]) for k, v, var in given if v is not None or var in env}
    kwargs.update({k: int(kwargs[k]) for k in ("num_processes", "process_id") if k in kwargs})
    try:
        jax.distributed.initialize(**kwargs)
    except (ValueError, RuntimeError) as e:
        raise TrainError(f"--distributed auto: no cluster found ({_one_line(e)}); jax detects "
                         f"{', '.join(CLUSTER_ENVIRONMENTS)} or JAX_COORDINATOR_ADDRESS with JAX_NUM_PROCESSES and "
                         f"JAX_PROCESS_ID; on one host drop --distributed") from None


def _train_tokenizer(ds, normalizer, out_path: pathlib.Path, vocab: int) -> pathlib.Path:
    from psr_train.prompts import prompt_sentences, train_tokenizer

    from psr_jax.data.rlds import TRAIN

    return train_tokenizer(prompt_sentences(ds.sensor_episodes(TRAIN), normalizer), out_path.with_suffix(""), vocab)


def train(config: TrainConfig, paths: RunPaths, *, fresh: bool = False, preset_name: str = "",
          log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Runs (or resumes) one stage; returns a summary (final metrics, last evaluation, output paths).

    The body is the list of the program's phases, each a function below (the loop: psr_train.loop)."""
    import contextlib

    import jax
    from psr_train import logs, loop
    from psr_train.checkpoints import RunCheckpoints

    t_start = time.perf_counter()
    main = jax.process_index() == 0
    log = log or (logs.say if main else (lambda s: None))

    run = resolve_run(config, paths, fresh=fresh)  # every check; nothing written yet
    config = run.config
    mesh = build_mesh(config)
    normalizer = _dataset_normalizer(run.dataset)
    tokenizer = write_run_dir(run, normalizer, main=main, log=log)
    _log_run(run, mesh, log)

    k_init, k_run, k_eval = run_keys(config)
    model, num_params, trainable, frozen = initial_params(run, mesh, k_init, log)
    layout = state_layout(config, trainable, frozen, mesh, k_run)
    data = build_data(run, mesh, normalizer, tokenizer)
    with contextlib.ExitStack() as closing:
        ckpts = RunCheckpoints(run.out, save_every=config.save_every, keep=config.keep)
        closing.callback(ckpts.close)
        closing.callback(data.loader.close)
        # SIGTERM from here on checkpoints the step in flight and stops (psr_train.loop: Preempted).
        notice = closing.enter_context(loop.StopNotice().installed())
        state = restore_or_init(run, ckpts, layout, trainable, data.loader, log)
        del trainable  # the state holds its own copy
        # A finished run rerun (e.g. to rewrite its policy in another policy.dtype) takes no step: no compile.
        step, step_program = (compile_step(model, config, layout, state, frozen, data.example_batch, mesh, log)
                              if (run.resume_step or 0) < config.steps else (None, None))
        run_eval = heldout_evaluation(model, config, layout, frozen, data, mesh, k_eval)
        metrics_log = logs.MetricsLog(run.out, resume_step=run.resume_step, enabled=main)
        closing.callback(metrics_log.close)
        try:
            end = loop.train_loop(config, state, step=step, frozen=frozen, loader=data.loader, ckpts=ckpts,
                                  run_eval=run_eval, metrics_log=metrics_log, resume_step=run.resume_step,
                                  title=STAGE_TITLE[config.stage], log=log, main=main, notice=notice)
        except loop.DivergedError as e:
            raise TrainError(str(e)) from None
        return finish(run, end, model=model, frozen=frozen, data=data, num_params=num_params, mesh=mesh,
                      k_eval=k_eval, t_start=t_start, main=main, log=log, step_program=step_program)


@dataclasses.dataclass(frozen=True)
class Run:
    """One run as the start checks resolved it (before anything in RUN_DIR is written)."""

    config: TrainConfig  # resolved against the dataset (psr_train.config.resolve_data), as config.json records
    paths: RunPaths
    out: pathlib.Path  # RUN_DIR, absolute
    mode: str  # run_state's answer: 'new' | 'fresh' | 'resume' | 'restart'
    resume_step: int | None  # the latest checkpoint's step when resuming, else None
    dataset: Any  # psr_jax.data.rlds.RLDSDataset, checked by _check_dataset
    pi05_from: Any  # psr_train.pi05_source.Pi05Source


def resolve_run(config: TrainConfig, paths: RunPaths, *, fresh: bool) -> Run:
    """Every start check, writing nothing: the tokenizer a PaliGemma vocabulary needs, RUN_DIR's state
    (`run_state`), the dataset and the config resolved against it, --init and --pi05, where pi0.5 comes
    from (psr_train.pi05_source), and a resumed run's config against its config.json."""
    from psr_train import pi05_source
    from psr_train.checkpoints import existing_steps

    out = paths.out.expanduser().resolve()
    if config.requires_tokenizer and config.data.tokenizer is None:
        raise TrainError(f"data.tokenizer is required: pi05.vocab_size {config.pi05.vocab_size} is PaliGemma's "
                         f"vocabulary; pass --set data.tokenizer=PATH (PaliGemma's SentencePiece model, the file "
                         f"openpi downloads as paligemma_tokenizer.model)")
    mode = run_state(out, fresh)
    ds = _check_dataset(paths.data, config)
    config = cfg_lib.resolve_data(config, ds)  # the dataset's delta mask / action space, as config.json records
    if paths.init is not None and config.method != "psr_vla":
        raise TrainError(f"--init {paths.init}: method {config.method!r} has no PSR encoder to initialise from a "
                         f"Stage-1 run; omit --init (or pass --init none)")
    if paths.init is not None and not (paths.init / PSR_PARAMS).is_dir():
        raise TrainError(f"--init {paths.init}: not a finished Stage-1 run ({paths.init / PSR_PARAMS} is missing)")
    if paths.pi05 is not None and not str(paths.pi05).startswith("gs://") and not paths.pi05.is_dir():
        raise TrainError(f"--pi05 {paths.pi05}: no such directory")
    try:
        pi05_from = pi05_source.choose(paths.pi05, init=paths.init, out=out, resuming=mode == "resume",
                                       seed=config.pi05_seed)
    except pi05_source.Pi05SourceError as e:
        raise TrainError(str(e)) from None
    resume_step = None
    if mode == "resume":
        saved = out / CONFIG
        if saved.exists():
            diff = cfg_lib.config_differences(json.loads(saved.read_text()), config.to_dict())
            if diff:
                raise TrainError(f"--out {out}: config differs from the run's {saved}: {'; '.join(diff[:5])}"
                                 + (f" (and {len(diff) - 5} more)" if len(diff) > 5 else "")
                                 + "; pass the same --set values (and --method), or --fresh to start over")
        resume_step = existing_steps(out)[-1]
    return Run(config=config, paths=paths, out=out, mode=mode, resume_step=resume_step, dataset=ds,
               pi05_from=pi05_from)


def build_mesh(config: TrainConfig, devices: Any = None) -> Any:
    """The device mesh of `sharding.mesh` (batch x fsdp) over `devices` (default: every device of every
    process; `psr plan`: a target's deviceless ones), checked to divide the global batch."""
    from psr_jax import sharding as sh

    mesh = sh.make_mesh(sh.MeshShape.parse(config.sharding.mesh), devices)
    sh.check_batch_divisible(config.data.batch_size, mesh)
    return mesh


def _dataset_normalizer(ds: Any) -> Any:
    from psr_jax.data.normalization import TaskNormalizer

    return TaskNormalizer({t: ds.norm_stats(t) for t in ds.tasks})


def tokenizer_source(config: TrainConfig, paths: RunPaths, out: pathlib.Path, mode: str) -> pathlib.Path | None:
    """The SentencePiece model the run tokenizes its prompts with: `data.tokenizer` when given, else the
    resumed run's own, else the --init run's; None: train one on the prompts (a test checkpoint's vocabulary)."""
    if config.data.tokenizer is not None:
        given = pathlib.Path(config.data.tokenizer).expanduser()
        if not given.is_file():
            raise TrainError(f"data.tokenizer {given}: no such file")
        return given
    if mode == "resume" and (out / TOKENIZER).is_file():
        return out / TOKENIZER
    if paths.init is not None and (paths.init / TOKENIZER).is_file():
        return paths.init / TOKENIZER
    return None


def write_run_dir(run: Run, normalizer: Any, *, main: bool, log: Callable[[str], None]) -> Any:
    """RUN_DIR's fixed files (psr_train.run_files): emptied first with --fresh; a run that starts from step
    0 writes config.json and the norm stats; the tokenizer is copied in (or trained on the prompts). Only
    process 0 writes, the others wait for it. Returns the tokenizer, checked against pi05.vocab_size."""
    import jax
    from jax.experimental import multihost_utils

    from openpi_bridge.norm_stats import save_norm_stats
    from openpi_bridge.tokenizer import PaligemmaTokenizer

    config, out, ds = run.config, run.out, run.dataset
    tok_source = tokenizer_source(config, run.paths, out, run.mode)
    if run.mode == "fresh":
        if main:
            for child in out.iterdir():
                shutil.rmtree(child) if child.is_dir() else child.unlink()
    if main:
        out.mkdir(parents=True, exist_ok=True)
        if run.mode in ("new", "fresh", "restart"):
            (out / CONFIG).write_text(json.dumps(config.to_dict(), indent=1) + "\n")
            for task in ds.tasks:
                save_norm_stats(out / NORM_STATS / task, ds.norm_stats(task))
        if tok_source is None:
            log("training a SentencePiece tokenizer on the training prompts (the checkpoint is a test model) ...")
            tok_source = _train_tokenizer(ds, normalizer, out / TOKENIZER, min(config.data.tokenizer_vocab,
                                                                               config.pi05.vocab_size))
        elif tok_source.resolve() != (out / TOKENIZER).resolve():
            shutil.copyfile(tok_source, out / TOKENIZER)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("psr-train-run-dir")
    tokenizer = PaligemmaTokenizer(out / TOKENIZER, max_len=config.pi05.max_token_len)
    if tokenizer.vocab_size > config.pi05.vocab_size:
        raise TrainError(f"tokenizer {out / TOKENIZER} has {tokenizer.vocab_size} pieces, pi05.vocab_size is "
                         f"{config.pi05.vocab_size}")
    return tokenizer


def _log_run(run: Run, mesh: Any, log: Callable[[str], None]) -> None:
    import jax

    log(f"psr train {run.config.stage}: {run.mode} run in {run.out}")
    log("config: " + json.dumps(run.config.to_dict()))
    log(f"devices: {jax.device_count()} ({jax.process_count()} processes); mesh batch={mesh.shape['batch']} x "
        f"fsdp={mesh.shape['fsdp']}; global batch {run.config.data.batch_size}")


def run_keys(config: TrainConfig) -> tuple[Any, Any, Any]:
    """(init, run, eval) keys of the run's seed: the parameters' init, the step key, the evaluation's draws."""
    import jax

    return tuple(jax.random.split(jax.random.key(config.seed, impl=config.rng_impl), 3))


class InitialParams(NamedTuple):
    model: Any  # the method (psr_jax.methods.get_method)
    num_params: dict[str, int]  # per parameter group and "total"
    trainable: Any  # the stage's trainable top-level keys (ShapeDtypeStructs when resuming: the restore target)
    frozen: Any  # the frozen part the stage's loss reads (psr_jax.partition.frozen_used)


def initial_params(run: Run, mesh: Any, k_init: Any, log: Callable[[str], None]) -> InitialParams:
    """The method's parameters on the mesh, before the optimizer: pi0.5 (`_pi05_params`) and the method's
    own leaves (`_method_params`), split into the stage's trainable and frozen parts. A resumed run gets
    shapes (the restore target) wherever its checkpoint holds the leaves."""
    from psr_jax import partition

    config, stage = run.config, run.config.stage
    model, every, abstract, num_params = stage_model(config)
    log(f"method {config.method}: {num_params['total']:,} parameters ("
        + ", ".join(f"{g} {n:,}" for g, n in num_params.items() if g != "total") + ")")
    pi05 = _pi05_params(run, abstract, mesh, log)
    psr = _method_params(run, model, abstract, every, mesh, k_init)
    trainable, frozen = partition.split({**pi05, **psr}, stage)
    # Only the frozen part the stage's loss reads stays on the devices (Stage 1: SigLIP, not the Gemma
    # mixture; Stage 2: nothing, the decoder was never loaded). bench/memory.py shows what this saves.
    return InitialParams(model, num_params, trainable, partition.frozen_used(frozen, stage))


def stage_model(config: TrainConfig) -> tuple[Any, dict[str, Any], dict[str, Any], dict[str, int]]:
    """(the method, its whole abstract tree, the stage's tree: Stage 2 never loads the decoder, the
    parameter count per group and "total")."""
    from psr_jax import partition
    from psr_jax.methods import count_params, get_method

    model = get_method(config.method, config.model, remat=config.remat)
    every = model.abstract_params()  # the method's whole tree (traced once: the init reuses it)
    abstract = every
    if config.stage == "stage2":
        abstract = {k: v for k, v in every.items() if k != "psr_decoder"}  # never loaded in Stage 2
    num_params = {g: count_params(sub) for g, sub in partition.groups(abstract).items()}
    num_params["total"] = count_params(abstract)
    return model, every, abstract, num_params


def pi05_abstract(config: TrainConfig, abstract: Mapping[str, Any]) -> dict[str, Any]:
    """pi0.5's leaves of the stage's tree in the dtype the run holds them in (Stage 1: frozen_dtype;
    Stage 2: pi05.param_dtype), as ShapeDtypeStructs."""
    import jax
    import jax.numpy as jnp

    from psr_jax import partition

    dtype = jnp.dtype(config.pi05.param_dtype if config.stage == "stage2" else config.frozen_dtype)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, dtype if jnp.issubdtype(x.dtype, jnp.floating)
                                                       else x.dtype),
                        {k: abstract[k] for k in partition.PI05_KEYS})


def placed(tree: Any, mesh: Any, min_size: int) -> Any:
    """ShapeDtypeStructs of `tree` carrying the one sharding rule's placement on `mesh`."""
    import jax

    from psr_jax import sharding as sh

    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree,
                        sh.param_shardings(tree, mesh, min_size))


def abstract_params(config: TrainConfig, mesh: Any) -> InitialParams:
    """`initial_params` without a parameter: the same split into trainable and frozen (the frozen part the
    loss reads), the same dtypes and shardings, as placed ShapeDtypeStructs (`psr plan`)."""
    from psr_jax import partition

    model, _, abstract, num_params = stage_model(config)
    own = {k: abstract[k] for k in abstract if k not in partition.PI05_KEYS}  # drawn as model.init_* draws them
    tree = placed({**pi05_abstract(config, abstract), **own}, mesh, config.sharding.min_size)
    trainable, frozen = partition.split(tree, config.stage)
    return InitialParams(model, num_params, trainable, partition.frozen_used(frozen, config.stage))


def _pi05_params(run: Run, abstract: Mapping[str, Any], mesh: Any, log: Callable[[str], None]) -> dict[str, Any]:
    """pi0.5's leaves in the stage's dtype (Stage 1: frozen_dtype; Stage 2: pi05.param_dtype), read from
    `run.pi05_from`; only shapes when resuming a stage that trains all of pi0.5 (Stage 2)."""
    import jax
    import jax.numpy as jnp
    from psr_train import pi05_source

    from openpi_bridge.checkpoint import CheckpointFormatError, CheckpointMismatchError
    from psr_jax import partition

    config, stage = run.config, run.config.stage
    pi05_tree = placed(pi05_abstract(config, abstract), mesh, config.sharding.min_size)
    pi05_dtype = jnp.dtype(config.pi05.param_dtype if stage == "stage2" else config.frozen_dtype)
    if run.resume_step is not None and all(partition.is_trainable(k, stage) for k in pi05_tree):
        # Resuming a stage that trains all of pi0.5 (Stage 2): the checkpoint holds every leaf, so the base
        # checkpoint is not read at all (only shapes: the restore target).
        return pi05_tree
    try:
        pi05 = pi05_source.load(run.pi05_from, config.pi05,
                                jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), pi05_tree),
                                dtype=pi05_dtype, out=run.out, shardings=jax.tree.map(lambda x: x.sharding, pi05_tree))
    except (FileNotFoundError, CheckpointFormatError, CheckpointMismatchError) as e:
        raise TrainError(f"pi0.5 from {run.pi05_from.describe()}: {_one_line(e)}") from None
    log(f"pi0.5 from {run.pi05_from.describe()}")
    return pi05


def _method_params(run: Run, model: Any, abstract: Mapping[str, Any], every: Mapping[str, Any], mesh: Any,
                   k_init: Any) -> dict[str, Any]:
    """The method's own leaves of `abstract` (PSR-VLA's encoder, injections, decoder; a baseline's head),
    freshly drawn from `k_init` (Stage 2 --init: Stage 1's trained encoder in place of the fresh one); only
    shapes when resuming (the checkpoint holds them). `every`: the method's whole tree (`abstract_params`)."""
    import jax
    import jax.numpy as jnp

    from openpi_bridge.checkpoint import CheckpointFormatError, CheckpointMismatchError, load_params
    from psr_jax import partition
    from psr_jax import sharding as sh

    paths, min_size = run.paths, run.config.sharding.min_size
    psr_abstract = {k: abstract[k] for k in abstract if k not in partition.PI05_KEYS}
    if run.resume_step is not None:
        return placed(psr_abstract, mesh, min_size)
    # One init program for both stages: every fresh leaf of the method is drawn (the same values as drawing
    # only the stage's: each top-level key has its own split of k_init) and Stage 2 drops the decoder after,
    # so Stage 1 and Stage 2 of one config and mesh compile it once (the persistent compilation cache).
    own = {k: every[k] for k in every if k not in partition.PI05_KEYS}
    fresh = jax.jit(lambda k: _init_method_leaves(model, k, own), out_shardings=sh.param_shardings(own, mesh, min_size))
    psr = {k: v for k, v in fresh(k_init).items() if k in psr_abstract}
    if paths.init is not None:  # Stage 2 from Stage 1: its trained encoder (fresh injections)
        enc_abstract = {"psr_encoder": every["psr_encoder"], "psr_decoder": every["psr_decoder"]}
        try:
            loaded = load_params(paths.init / PSR_PARAMS, enc_abstract, dtype=jnp.float32,
                                 shardings=sh.param_shardings(enc_abstract, mesh, min_size))
        except (FileNotFoundError, CheckpointFormatError, CheckpointMismatchError) as e:
            raise TrainError(f"--init {paths.init}: {_one_line(e)} (Stage 1 ran with another psr config?)") from None
        psr["psr_encoder"] = loaded["psr_encoder"]
    return psr


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """The optimizer and where the training state lives: its shapes and shardings (and the frozen tree's)."""

    optimizer: Any  # optax.GradientTransformation (config.optimizer.make())
    schedule: Any  # the learning-rate schedule the step logs
    ema_decay: float | None
    rng_data: Any  # key data of the run's step key
    abstract: Any  # TrainState of ShapeDtypeStructs
    sharding: Any  # TrainState of shardings (rng replicated)
    frozen_sharding: Any


def state_layout(config: TrainConfig, trainable: Any, frozen: Any, mesh: Any, k_run: Any) -> StateLayout:
    """The optimizer of `config.optimizer` and the state's shapes and shardings for `trainable`."""
    import jax
    from psr_train import step as step_lib

    from psr_jax import sharding as sh

    optimizer = config.optimizer.make()
    rng_data = jax.random.key_data(k_run)
    ema_decay = config.optimizer.ema_decay
    abs_state = step_lib.abstract_state(
        jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), trainable), optimizer, rng_data,
        ema=ema_decay is not None)
    state_sharding = step_lib.state_shardings(abs_state, mesh, config.sharding.min_size)
    return StateLayout(optimizer=optimizer, schedule=config.optimizer.schedule(), ema_decay=ema_decay,
                       rng_data=rng_data, abstract=abs_state,
                       sharding=state_sharding.replace(rng=sh.replicated(mesh)),
                       frozen_sharding=jax.tree.map(lambda x: x.sharding, frozen))


@dataclasses.dataclass(frozen=True)
class RunData:
    """The training batches and the held-out ones, with what the served policy must know about them."""

    loader: Any  # WindowLoader over the train split (its normalizer: `normalizer`)
    normalizer: Any  # the loader's (with the stats it computed: delta actions)
    window_config: Any
    input_masks: dict[str, Any] | None  # per task (data.input_channel_masks == "dataset"), else None
    held_batches: list[Any]  # data.eval_batches of the held-out split ([]: no evaluation)
    example_batch: Any  # the shapes and shardings the step compiles for


def build_data(run: Run, mesh: Any, normalizer: Any, tokenizer: Any) -> RunData:
    """The train split's loader (sharded onto the mesh) and the held-out batches the evaluations read."""
    from psr_jax.data.loader import LoaderConfig, WindowLoader
    from psr_jax.data.rlds import HELDOUT, TRAIN
    from psr_jax.data.windowing import WindowConfig

    config, ds, d = run.config, run.dataset, run.config.data
    window_config = WindowConfig.from_psr(config.psr, image_size=config.pi05.image_resolution,
                                          delta_action_mask=d.delta_action_mask)
    input_masks = {t: ds.input_channel_masks(t) for t in ds.tasks} if d.input_channel_masks == "dataset" else None
    try:
        loader = WindowLoader(ds, window_config, LoaderConfig(batch_size=d.batch_size, seed=d.seed, split=TRAIN,
                                                              prefetch=d.prefetch, num_workers=d.num_workers),
                              normalizer=normalizer, tokenizer=tokenizer.tokenize, mesh=mesh, input_masks=input_masks)
        normalizer = loader.normalizer  # with the stats the loader computed (delta actions: the policy needs them)
        held_loader = WindowLoader(ds, window_config, LoaderConfig(batch_size=d.batch_size, seed=d.seed + 1,
                                                                   split=HELDOUT, prefetch=0,
                                                                   num_workers=d.num_workers),
                                   normalizer=normalizer, tokenizer=tokenizer.tokenize, mesh=mesh,
                                   input_masks=input_masks)
    except (ValueError, KeyError) as e:
        raise TrainError(f"--data {run.paths.data}: {_one_line(e)}") from None
    n_eval = min(d.eval_batches, held_loader.batches_per_epoch)
    held_batches = [held_loader.build_batch(0, b) for b in range(n_eval)]  # eval_batches=0: no evaluation
    held_loader.close()
    example_batch = held_batches[0] if held_batches else loader.build_batch(0, 0)
    return RunData(loader=loader, normalizer=normalizer, window_config=window_config, input_masks=input_masks,
                   held_batches=held_batches, example_batch=example_batch)


def restore_or_init(run: Run, ckpts: Any, layout: StateLayout, trainable: Any, loader: Any,
                    log: Callable[[str], None]) -> Any:
    """The training state: a resumed run's latest checkpoint (its config checked against this run's, the
    loader put back where it stopped, the step checked), else a fresh state of `trainable`."""
    import jax
    from psr_train import step as step_lib
    from psr_train.checkpoints import CheckpointError

    step = run.resume_step
    try:
        if step is None:
            return step_lib.init_state(trainable, layout.optimizer, layout.rng_data, layout.sharding,
                                       ema=layout.ema_decay is not None)
        where = ckpts.root / str(step)
        target = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), layout.abstract,
                              layout.sharding)
        diff = cfg_lib.config_differences(ckpts.read_config(step), run.config.to_dict())
        if diff:
            raise TrainError(f"checkpoint {where}: config differs: {'; '.join(diff[:5])}")
        state, loader_state = ckpts.restore(step, target)
        try:
            loader.restore(loader_state)
        except (ValueError, KeyError) as e:
            raise TrainError(f"checkpoint {where}: loader state: {_one_line(e)}") from None
        if int(state.step) != step:
            raise TrainError(f"checkpoint {where} holds step {int(state.step)}")
        log(f"resumed from {where} (step {step}, loader epoch {loader_state['epoch']} batch {loader_state['batch']})")
        return state
    except CheckpointError as e:
        raise TrainError(str(e)) from None


def compile_step(model: Any, config: TrainConfig, layout: StateLayout, state: Any, frozen: Any,
                 example_batch: Any, mesh: Any, log: Callable[[str], None]) -> tuple[Any, dict[str, Any]]:
    """The stage's train step (psr_train.step), compiled for the state and batch shardings; logs the
    per-device memory plan. Also returns what result.json records of the program (`step_program`: its
    memory analysis and the SHA-256 of its lowered text, which `psr plan` reports for the same run)."""
    import hashlib

    import jax
    from psr_train import logs
    from psr_train.targets import memory_of

    from psr_jax import sharding as sh

    step_fn = train_step_fn(model, config, layout, jax.tree.map(lambda x: x.sharding, example_batch), mesh)
    with logs.announce(f"compiling the {STAGE_TITLE[config.stage]} step", log):
        lowered = step_fn.lower(state, frozen, example_batch)
        compiled = lowered.compile()
    log(logs.memory_plan(compiled, {
        "trainable parameters": sh.bytes_per_device(state.trainable),
        "optimizer state": sh.bytes_per_device(state.opt_state),
        **({"parameter EMA": sh.bytes_per_device(state.ema)} if state.ema is not None else {}),
        "frozen parameters": sh.bytes_per_device(frozen),
    }))
    return compiled, {"memory": memory_of(compiled), "program_sha256": hashlib.sha256(lowered.as_text().encode()).hexdigest()}


def train_step_fn(model: Any, config: TrainConfig, layout: StateLayout, batch_sharding: Any, mesh: Any) -> Any:
    """The stage's jitted train step (psr_train.step) for the layout's state and frozen shardings and
    `batch_sharding`: what `compile_step` compiles and `psr plan` compiles for a target."""
    from psr_train import step as step_lib

    loss_fn = step_lib.make_loss_fns(model)[config.stage]
    return step_lib.make_train_step(loss_fn, layout.optimizer, layout.schedule, rng_impl=config.rng_impl,
                                    mesh=mesh, state_sharding=layout.sharding, frozen_sharding=layout.frozen_sharding,
                                    batch_sharding=batch_sharding, ema_decay=layout.ema_decay)


def heldout_evaluation(model: Any, config: TrainConfig, layout: StateLayout, frozen: Any, data: RunData,
                       mesh: Any, k_eval: Any) -> Callable[[Any], dict[str, float]] | None:
    """state -> the `eval/` row of the held-out batches (psr_train.evaluation: Stage 1's errors against
    persistence, Stage 2's action errors), on the served parameters; None without held-out batches."""
    import jax
    from psr_train import evaluation
    from psr_train import step as step_lib

    from psr_jax import partition
    from psr_jax import sharding as sh

    if not data.held_batches:
        return None
    held_batches = data.held_batches
    batch_sharding = jax.tree.map(lambda x: x.sharding, data.example_batch)
    eval_params_sharding = (layout.sharding.trainable, layout.frozen_sharding)
    if config.stage == "stage1":
        ev = evaluation.make_stage1_eval(model)
        ev_jit = jax.jit(lambda t, f, b: ev(partition.merge(t, f), b),
                         in_shardings=(*eval_params_sharding, batch_sharding), out_shardings=sh.replicated(mesh))

        def run_eval(st) -> dict[str, float]:
            return evaluation.stage1_heldout(lambda p, b: ev_jit(p[0], p[1], b), (step_lib.served_trainable(st), frozen),
                                             held_batches)
    else:
        ev = evaluation.make_stage2_eval(model, config.eval_flow_steps)
        ev_jit = jax.jit(lambda t, f, r, b: ev(partition.merge(t, f), r, b),
                         in_shardings=(*eval_params_sharding, sh.replicated(mesh), batch_sharding),
                         out_shardings=sh.replicated(mesh))

        def run_eval(st) -> dict[str, float]:
            return evaluation.stage2_heldout(lambda p, r, b: ev_jit(p[0], p[1], r, b),
                                             (step_lib.served_trainable(st), frozen), held_batches, k_eval)
    return run_eval


def finish(run: Run, end: Any, *, model: Any, frozen: Any, data: RunData, num_params: Mapping[str, int],
           mesh: Any, k_eval: Any, t_start: float, main: bool, log: Callable[[str], None],
           step_program: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The stage's outputs from the served parameters (the EMA when kept): Stage 1's RUN_DIR/psr_params/
    (encoder + decoder, --init of Stage 2), Stage 2's RUN_DIR/policy/; then RUN_DIR/result.json, returned."""
    import jax
    from psr_train import step as step_lib

    from openpi_bridge.checkpoint import save_params

    config, out, stage, paths, ds = run.config, run.out, run.config.stage, run.paths, run.dataset
    result: dict[str, Any] = {"stage": stage, "method": config.method, "num_params": num_params,
                              "run_dir": str(out), "data": str(paths.data), "pi05": run.pi05_from.describe(),
                              "init": None if paths.init is None else str(paths.init), "steps": end.steps,
                              "final": end.last, "first_loss": end.first_loss, "heldout": end.heldout,
                              "sharding": sharding_report(end.state, frozen, mesh),
                              "step_program": step_program,  # None: a finished run rerun (nothing compiled)
                              "wall_s": time.perf_counter() - t_start}
    served = step_lib.served_trainable(end.state)  # the EMA when the run keeps one (optimizer.ema_decay)
    if stage == "stage1":  # every process takes part (orbax), each writing its shards
        save_params(out / PSR_PARAMS, {k: served[k] for k in ("psr_encoder", "psr_decoder")}, overwrite=True)
        result["psr_params"] = str(out / PSR_PARAMS)
    if stage == "stage2":  # every process takes part (orbax), each writing its shards, as psr_params/
        from psr_train.policy import save_policy

        full = {**frozen, **served}  # the global arrays (the EMA if kept), never gathered on one host
        task = ds.tasks[0]
        normalizer = data.normalizer
        save_policy(out / POLICY, model=model, params=full, task=task,
                    norm_stats_dir_or_stats=normalizer.task_stats(task), tokenizer_model_path=out / TOKENIZER,
                    window_config=data.window_config, num_steps=config.eval_flow_steps,
                    action_space=config.data.action_space, input_masks=(data.input_masks or {}).get(task),
                    rng=jax.random.fold_in(k_eval, 10**6), overwrite=True,
                    norm_stats_by_task={t: normalizer.task_stats(t) for t in ds.tasks},
                    camera_image_size=tuple(ds.spec.image_size), dtype=config.policy.dtype)
        result["policy"] = str(out / POLICY)
        result["policy_dtype"] = config.policy.dtype
    if main:
        (out / RESULT).write_text(json.dumps(result, indent=1, default=float) + "\n")
    log(f"psr train {stage}: {end.steps} steps in {result['wall_s']:.1f} s; outputs in {out}")
    return result


def _init_method_leaves(model: Any, rng: Any, keep: Mapping[str, Any]) -> dict[str, Any]:
    """Fresh parameters of the method's own (non-pi0.5) top-level keys in `keep`: PSR-VLA's encoder,
    injections (and decoder), or a baseline's head; plain pi0.5 has none."""
    if hasattr(model, "init_psr"):
        fresh = model.init_psr(rng)
    elif getattr(model, "key", None) is not None:
        fresh = {model.key: model.init_head(rng)}
    else:
        fresh = {}
    return {k: v for k, v in fresh.items() if k in keep}


def sharding_report(state: Any, frozen: Any, mesh: Any) -> dict[str, Any]:
    """Over the fsdp-sharded leaves of the state and the frozen tree: how many, and the largest
    (bytes on one device x fsdp size / leaf bytes), 1.0 when every device holds exactly 1/F."""
    import jax
    import numpy as np

    f = mesh.shape["fsdp"]
    ratios, sharded_bytes, total_bytes = [], 0, 0
    for leaf in jax.tree.leaves((state.trainable, state.opt_state, frozen)):
        if not isinstance(leaf, jax.Array):
            continue
        total_bytes += leaf.nbytes
        if "fsdp" not in [a for a in leaf.sharding.spec if a is not None]:
            continue
        per_device = max(int(np.prod(s.data.shape)) * leaf.dtype.itemsize for s in leaf.addressable_shards)
        ratios.append(per_device * f / leaf.nbytes)
        sharded_bytes += leaf.nbytes
    return {"fsdp": f, "batch": mesh.shape["batch"], "fsdp_sharded_leaves": len(ratios),
            "max_bytes_ratio": max(ratios) if ratios else None, "sharded_bytes": sharded_bytes,
            "total_bytes": total_bytes}


# -------------------------------------------------------------------------------------------------
# CLI


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    config = cfg_lib.preset(args.preset, args.stage)
    config = cfg_lib.apply_overrides(config, args.set or [])
    flags = {"steps": args.steps, "save_every": args.save_every, "keep": args.keep, "log_every": args.log_every,
             "eval_every": args.eval_every}
    config = config.replace(**{k: v for k, v in flags.items() if v is not None})
    if args.mesh is not None:
        config = config.replace(sharding=dataclasses.replace(config.sharding, mesh=args.mesh))
    return config


def _main(args: argparse.Namespace) -> int:
    try:
        _distributed(args)
        config = config_from_args(args)
        init = None
        if args.stage == "stage2":
            if args.method is not None:
                config = config.replace(method=args.method)
            if args.init is None and config.method == "psr_vla":
                raise TrainError("stage2 needs --init STAGE1_RUN_DIR (or --init none for a fresh encoder)")
            if args.init is not None and args.init.lower() != "none":
                init = pathlib.Path(args.init).expanduser().resolve()
                if not init.is_dir():
                    raise TrainError(f"--init {args.init}: no such directory")
        paths = RunPaths(data=pathlib.Path(args.data).expanduser().resolve(),
                         pi05=_resolve_pi05(args.pi05, config, args.preset),
                         out=pathlib.Path(args.out), init=init)
        train(config, paths, fresh=args.fresh, preset_name=args.preset)
        return 0
    except Exception as e:
        from psr_train.loop import Preempted

        if isinstance(e, Preempted):  # SIGTERM: checkpointed; 128 + SIGTERM tells a scheduler it did not finish
            sys.stderr.write(f"psr train {args.stage}: {e}\n")
            return PREEMPTED_EXIT
        from psr_jax.sharding import MeshSpecError

        if args.debug or not isinstance(e, (TrainError, cfg_lib.ConfigError, MeshSpecError, FileNotFoundError)):
            raise
        sys.stderr.write(f"psr train {args.stage}: {_one_line(e)}\n")
        return 2
    finally:
        import jax

        if jax.process_count() > 1:
            jax.distributed.shutdown()


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("train", help="Stage 1 / Stage 2 training (sharded, checkpointed, resumable)",
                              description=__doc__.split("\n\n")[0])
    stages = p.add_subparsers(dest="stage", required=True)
    for stage in STAGES:
        s = stages.add_parser(stage, help={"stage1": "PSR encoder + decoder on Eq. (1), pi0.5 frozen",
                                           "stage2": "pi0.5 + encoder + injections on flow matching"}[stage])
        s.add_argument("--preset", default="sim_tiny", help=f"{', '.join(cfg_lib.PRESETS)} (default sim_tiny)")
        s.add_argument("--data", required=True, help="dataset directory (psr sim generate / an RLDS dataset)")
        s.add_argument("--pi05", default=None, help="openpi params/ directory (default with sim_tiny: the embedded "
                                                    "tiny test checkpoint)")
        if stage == "stage2":
            s.add_argument("--init", default=None, help="a Stage-1 run directory, or 'none' for a fresh encoder "
                                                        "(baselines: omit it or 'none')")
            s.add_argument("--method", default=None, help="the Stage-2 method: pi05, forcevla, forcevla2 or psr_vla "
                                                          "(default psr_vla; the paper's baselines, psr_jax.methods)")
        s.add_argument("--out", required=True, help="run directory (resumed if it holds checkpoints)")
        s.add_argument("--steps", type=positive_int, default=None)
        s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field by its dotted path, e.g. psr.width=64, optimizer.peak_lr=1e-4")
        s.add_argument("--mesh", default=None, help="batch=B,fsdp=F (default: every device on fsdp)")
        s.add_argument("--save-every", type=nonnegative_int, default=None)
        s.add_argument("--keep", type=positive_int, default=None)
        s.add_argument("--log-every", type=positive_int, default=None)
        s.add_argument("--eval-every", type=nonnegative_int, default=None)
        s.add_argument("--fresh", action="store_true", help="discard an existing run in --out")
        s.add_argument("--distributed", default=None, choices=("auto",),
                       help="auto: jax.distributed.initialize() with no arguments (SLURM, TPU pod slices, Open MPI, "
                            "Kubernetes are detected; explicit --coordinator/--num-processes/--process-id still win)")
        s.add_argument("--coordinator", default=None, help="multi-host: HOST:PORT of process 0 "
                       "(or JAX_COORDINATOR_ADDRESS; with JAX_NUM_PROCESSES and JAX_PROCESS_ID)")
        s.add_argument("--num-processes", type=positive_int, default=None)
        s.add_argument("--process-id", type=nonnegative_int, default=None)
        s.add_argument("--debug", action="store_true", help="show tracebacks of expected errors")
        s.set_defaults(func=_main)

