"""`psr plan stage1|stage2|serve`: will a run fit, how is it sharded, what does a step cost, before it is queued.

    psr plan stage1|stage2 --preset P [--method M] --target T [--mesh batch=B,fsdp=F] [--set K=V ...]
                           [--pi05 DIR] [--json FILE]
    psr plan serve --preset P --target T [--set policy.dtype=bfloat16] [--json FILE]

Targets (`psr_train.targets`): `cpu:N` (N simulated CPU devices), `gpu:h100xN` (N > 8: N / 8 hosts, the
multi-process program), `tpu:v5e-N`, `tpu:v5p-N`, `tpu:v4-N` (N chips). GPU and TPU targets compile
deviceless: this machine runs the target's XLA compiler (JAX's CUDA plugin, libtpu: the `cuda12` / `tpu`
extras) with no accelerator attached.

The run is built as `psr train` builds it, by the same functions of `psr_train.run` (the config of the
preset, `--set` and `--mesh`; the mesh rule; the method and its stage's trainable / frozen split, the
frozen part the loss reads; the dtypes; the one sharding rule; the optimizer state, EMA included; the
jitted train step with explicit shardings and a donated state), but from shapes only: no data is read,
no parameter is materialized (`--pi05` is checked by its metadata alone). The batch is the loader's
(`abstract_batch`: schema keys at the model's sizes, split over both mesh axes). `serve` compiles the
served policy's sampling program (`psr_train.policy.make_sample_fn`: batch 1, Z and the injection K/V
computed once per call, `eval_flow_steps` Euler steps) on one device of the target, in `policy.dtype`.

Printed and written (`--json`):
    params_trainable, params_frozen      parameter counts of the step's two trees (serve: params_frozen 0)
    bytes_per_device                     the compiled program's memory analysis per device: arguments,
                                         outputs, temporaries, alias (outputs written into the donated
                                         state), generated code, and `peak` (XLA's peak where the backend
                                         reports one, else arguments + outputs + temporaries - alias)
    flops_per_step                       matmul and convolution FLOPs of one step over all devices, counted
                                         on the traced program with every scanned layer and flow step times
                                         its trip count, forward + rematerialized forward + backward
                                         (`xla_flops_per_device`: XLA's own cost analysis of the compiled
                                         program, which counts each loop body once, so it is far lower)
    step_s_at_40pct                      flops_per_step / (devices x the chip's dense bf16 peak x 0.4)
    largest_arrays                       the ten largest arguments per device: path, global shape, dtype,
                                         PartitionSpec, bytes per device
    windows_per_step, tokens_per_step    the global batch and the tokens its transformers see
    schedule                             steps, the optimizer's warmup / cosine / rates, EMA, checkpoints

A plan that does not fit the target's memory (H100 80 GiB, v5e 16 GiB, v5p 95 GiB, v4 32 GiB per chip)
prints one line naming the peak and the largest buffer and exits 2 (the JSON is still written).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import pathlib
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

from psr_train import config as cfg_lib
from psr_train.targets import GiB, Target, memory_of, parse_target

from openpi_bridge.errors import ExpectedError

PROGRAMS = ("stage1", "stage2", "serve")
UTILIZATION = 0.4  # the step-time estimate's share of the chip's bf16 peak


class PlanError(ExpectedError, ValueError):
    """A bad plan request (preset, flag, checkpoint metadata): one line, exit 2."""


class NoFitError(ExpectedError, ValueError):
    """The compiled plan needs more memory per device than the target has: one line, exit 2."""


# ------------------------------------------------------------------------------------------------------------
# Abstract inputs


def abstract_batch(config: Any, batch_size: int, stage: str) -> dict[str, Any]:
    """The loader's batch (psr_jax/data/schema.py keys, as model_inputs / training_targets read them) as
    ShapeDtypeStructs: images already float32[-1, 1] at the model's resolution, prompts tokenized.
    `config`: a PSRVLAConfig. Stage 1's targets or Stage 2's actions (the step ignores the other stage's)."""
    import jax
    import jax.numpy as jnp

    from psr_jax.data.schema import ACTION_KEYS, CAMERAS, HISTORY_KEYS, TARGET_KEYS

    p, c, b = config.pi05, config.psr, batch_size
    f32, i32, bool_ = jnp.float32, jnp.int32, jnp.bool_
    h, k, a, L = c.history, p.action_horizon, p.action_dim, p.max_token_len
    hw = tuple(p.image_resolution)
    s = jax.ShapeDtypeStruct
    shapes: dict[str, Any] = {
        "images": {cam: s((b, *hw, 3), f32) for cam in p.image_keys},
        "image_masks": {cam: s((b,), bool_) for cam in p.image_keys},
        "state": s((b, a), f32),
        "tokenized_prompt": s((b, L), i32),
        "tokenized_prompt_mask": s((b, L), bool_),
        "ft_history": s((b, h, c.ft_channels), f32),
        "joint_state_history": s((b, h, a), f32),
        "joint_effort_history": s((b, h, c.effort_channels), f32),
        "history_mask": s((b, h), bool_),
        "joint_mask": s((b, a), bool_),
        "ft_mask": s((b, c.ft_channels), bool_),  # channel masks (padded / absent channels)
        "effort_mask": s((b, c.effort_channels), bool_),
    }
    if stage == "stage1":
        shapes.update({
            "future_ft": s((b, c.horizon, c.ft_channels), f32),
            "future_effort": s((b, c.horizon, c.effort_channels), f32),
            "future_mask": s((b, c.horizon), bool_),
            "displacement": s((b, a), f32),
            "displacement_mask": s((b, a), bool_),
            "displacement_zero": s((b, a), f32),
        })
    else:
        shapes.update({"actions": s((b, k, a), f32), "action_mask": s((b, a), bool_), "action_pad_mask": s((b, k), bool_)})
    assert set(HISTORY_KEYS) <= set(shapes) and set(p.image_keys) <= set(CAMERAS)
    assert set(TARGET_KEYS if stage == "stage1" else ACTION_KEYS) <= set(shapes)
    return shapes


# ------------------------------------------------------------------------------------------------------------
# Measures of a compiled program


def _shape_of(v: Any) -> tuple[int, ...]:
    return tuple(int(d) for d in getattr(v.aval, "shape", ()))


def jaxpr_flops(jaxpr: Any) -> tuple[float, bool]:
    """(matmul + convolution FLOPs, exact) of a jaxpr: 2 x multiply-adds of every dot_general and
    conv_general_dilated, a scan's body times its length, a cond's costliest branch, every sub-jaxpr
    (pjit, remat, custom_jvp/vjp, shard_map) once. `exact` is False where a while loop (unknown trip
    count) was counted once."""
    total, exact = 0.0, True
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _), _ = eqn.params["dimension_numbers"]
            lhs = _shape_of(eqn.invars[0])
            total += 2.0 * math.prod(_shape_of(eqn.outvars[0])) * math.prod(lhs[i] for i in lc)
            continue
        if name == "conv_general_dilated":
            rhs = _shape_of(eqn.invars[1])
            dn = eqn.params["dimension_numbers"]
            out_feature = dn.rhs_spec[0]  # (out feature, in feature, spatial...)
            total += 2.0 * math.prod(_shape_of(eqn.outvars[0])) * math.prod(rhs) / rhs[out_feature]
            continue
        subs = [(k, v) for k, v in eqn.params.items() if _is_jaxpr(v)]
        subs += [(k, x) for k, v in eqn.params.items() if isinstance(v, (tuple, list)) for x in v if _is_jaxpr(x)]
        if name == "cond":
            counted = [jaxpr_flops(_open(j)) for _, j in subs]
            total += max(f for f, _ in counted)
            exact &= all(e for _, e in counted)
            continue
        times = eqn.params["length"] if name == "scan" else 1
        if name == "while":
            exact = False
        for _, j in subs:
            f, e = jaxpr_flops(_open(j))
            total += times * f
            exact &= e
    return total, exact


def _is_jaxpr(x: Any) -> bool:
    from jax.extend import core

    return isinstance(x, (core.Jaxpr, core.ClosedJaxpr))


def _open(j: Any) -> Any:
    return getattr(j, "jaxpr", j)


def _spec(sharding: Any) -> str:
    spec = getattr(sharding, "spec", None)
    return "replicated" if spec is None or all(a is None for a in spec) else str(tuple(spec))


def largest_arrays(tree: Any, n: int = 10) -> list[dict[str, Any]]:
    """The `n` largest leaves of a tree of placed ShapeDtypeStructs, by bytes per device."""
    import jax
    import numpy as np

    rows = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        shape = tuple(leaf.shape)
        sharding = leaf.sharding
        local = sharding.shard_shape(shape) if sharding is not None else shape
        rows.append({"path": jax.tree_util.keystr(path, simple=True, separator="/"), "shape": list(shape),
                     "dtype": np.dtype(leaf.dtype).name, "sharding": _spec(sharding),
                     "bytes_per_device": int(math.prod(local)) * np.dtype(leaf.dtype).itemsize})
    return sorted(rows, key=lambda r: -r["bytes_per_device"])[:n]


def _count(tree: Any) -> int:
    import jax

    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


def tokens_per_window(config: Any, program: str) -> dict[str, int]:
    """Tokens one window puts through the program's transformers (`config`: a TrainConfig): SigLIP's image
    patches per camera, the prompt, the action chunk (pi0.5's prefix + suffix, Stage 2 and serving; Stage 1
    runs SigLIP only), and the sensor frames the PSR encoder reads."""
    p, c = config.pi05, config.psr
    (h, w), (ph, pw) = p.image_resolution, p.siglip.patch_size
    image = len(p.image_keys) * (h // ph) * (w // pw)
    out = {"image": image, "sensor_frames": c.history}
    if program != "stage1":
        out.update(prompt=p.max_token_len, action=p.action_horizon)
    return out


def schedule_of(config: Any) -> dict[str, Any]:
    o = config.optimizer
    return {"steps": config.steps, "warmup_steps": o.warmup_steps, "decay_steps": o.decay_steps,
            "peak_lr": o.peak_lr, "decay_lr": o.decay_lr, "ema_decay": o.ema_decay,
            "clip_global_norm": o.clip_global_norm, "save_every": config.save_every, "eval_every": config.eval_every}


# ------------------------------------------------------------------------------------------------------------
# The plan


def _placed(tree: Any, shardings: Any) -> Any:
    import jax

    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def _check_pi05(path: pathlib.Path, config: Any, abstract: Mapping[str, Any]) -> None:
    """--pi05: the checkpoint's parameter metadata (no array read) holds pi0.5's tree at the config's shapes."""
    from psr_train.run import pi05_abstract

    from openpi_bridge.checkpoint import flatten_params, read_param_metadata

    try:
        meta = read_param_metadata(path)
    except Exception as e:  # orbax raises many types for a directory that is not a checkpoint
        raise PlanError(f"--pi05 {path}: not a params checkpoint ({' '.join(str(e).split())[:200]})") from None
    want = {p: tuple(int(d) for d in x.shape) for p, x in flatten_params(pi05_abstract(config, abstract)).items()}
    got = {p: shape for p, (shape, _) in meta.items()}
    diff = sorted(p for p in set(want) | set(got) if want.get(p) != got.get(p))
    if diff:
        raise PlanError(f"--pi05 {path}: {len(diff)} parameters differ from the config's pi0.5 (first: {diff[0]}: "
                        f"{got.get(diff[0], 'absent')} in the checkpoint, {want.get(diff[0], 'absent')} here)")


def plan_step(config: Any, target: Target, *, pi05: pathlib.Path | None = None,
              log: Callable[[str], None] = print) -> dict[str, Any]:
    """Compile the stage's train step of `config` for `target` from shapes only; the plan's measures."""
    import jax
    from psr_train import run as run_lib

    from psr_jax import sharding as sh

    devices = target.devices()
    mesh = run_lib.build_mesh(config, devices)
    params = run_lib.abstract_params(config, mesh)
    if pi05 is not None:
        _check_pi05(pi05, config, run_lib.stage_model(config)[2])
    _, k_run, _ = run_lib.run_keys(config)
    layout = run_lib.state_layout(config, params.trainable, params.frozen, mesh, k_run)
    batch = abstract_batch(config.model, config.data.batch_size, config.stage)
    batch = _placed(batch, sh.batch_shardings(batch, mesh))
    step_fn = run_lib.train_step_fn(params.model, config, layout, jax.tree.map(lambda x: x.sharding, batch), mesh)
    state = _placed(layout.abstract, layout.sharding)
    args = (state, params.frozen, batch)
    log(f"psr plan {config.stage}: {config.method}, {_count(params.trainable) / 1e9:.3f} B trainable + "
        f"{_count(params.frozen) / 1e9:.3f} B frozen parameters, batch {config.data.batch_size}, on {target.spec} "
        f"(mesh batch={mesh.shape['batch']} x fsdp={mesh.shape['fsdp']}, {target.hosts} host(s))")
    measures = _compile(step_fn, args, target, f"the {config.stage} step", log)
    return {"program": config.stage, "method": config.method, "mesh": dict(mesh.shape),
            "params_trainable": _count(params.trainable), "params_frozen": _count(params.frozen),
            "num_params": params.num_params, **measures,
            "largest_arrays": largest_arrays({"state": state, "frozen": params.frozen}),
            "windows_per_step": config.data.batch_size,
            "tokens_per_window": tokens_per_window(config, config.stage),
            "tokens_per_step": config.data.batch_size * sum(tokens_per_window(config, config.stage).values()),
            "schedule": schedule_of(config),
            "dtypes": {"frozen": config.frozen_dtype, "pi05_params": config.pi05.param_dtype,
                       "pi05_activations": config.pi05.dtype, "psr_activations": config.psr.dtype},
            "remat": config.remat}


def plan_serve(config: Any, target: Target, *, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Compile the served policy's sampling program (batch 1, one device of `target`) from shapes only."""
    import jax
    import jax.numpy as jnp
    from psr_train.policy import make_sample_fn, run_config, served_params

    from psr_jax.methods import get_method
    from psr_jax.model_inputs import model_inputs
    from psr_jax.psr_vla import config_from_dict, config_to_dict

    dtype = config.policy.dtype
    model_config = config_from_dict(run_config(config_to_dict(config.model), dtype))
    model = get_method(config.method, model_config, remat=False)  # as load_policy: nothing is differentiated
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.dtype(dtype) if jnp.issubdtype(
        x.dtype, jnp.floating) else x.dtype), served_params(model.abstract_params()))
    batch = {k: v for k, v in abstract_batch(model_config, 1, "stage2").items()
             if k not in ("actions", "action_mask", "action_pad_mask")}
    obs, sensors = model_inputs(batch)
    rng = jax.eval_shape(lambda: jax.random.key(0))
    device = target.devices()[0]
    on_device = jax.sharding.SingleDeviceSharding(device)
    args = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=on_device), (params, rng, obs, sensors))
    log(f"psr plan serve: {config.method} policy, {_count(params) / 1e9:.3f} B parameters in {dtype}, batch 1, "
        f"{config.eval_flow_steps} flow steps, on one device of {target.spec}")
    sample = make_sample_fn(model, config.eval_flow_steps)
    measures = _compile(sample, args, target, "the serving program", log)
    return {"program": "serve", "method": config.method, "mesh": None, "params_trainable": 0,
            "params_frozen": _count(params), "param_dtype": dtype, **measures,
            "largest_arrays": largest_arrays({"params": args[0]}), "windows_per_step": 1,
            "tokens_per_window": tokens_per_window(config, "serve"),
            "tokens_per_step": sum(tokens_per_window(config, "serve").values()),
            "schedule": {"flow_steps": config.eval_flow_steps, "cache_z": True}}


def _compile(fn: Any, args: tuple, target: Target, what: str, log: Callable[[str], None]) -> dict[str, Any]:
    t0 = time.perf_counter()
    traced = fn.trace(*args)
    flops, exact = jaxpr_flops(traced.jaxpr.jaxpr)
    platform = {"cpu": "cpu", "gpu": "cuda", "tpu": "tpu"}[target.platform]
    lowered = traced.lower() if target.platform == "cpu" else traced.lower(lowering_platforms=(platform,))
    t1 = time.perf_counter()
    log(f"  traced and lowered in {t1 - t0:.1f} s; compiling {what} for {target.spec} (minutes at paper size) ...")
    compiled = lowered.compile(target.compiler_options())
    t2 = time.perf_counter()
    log(f"  compiled in {t2 - t1:.1f} s")
    mem = memory_of(compiled)
    cost = compiled.cost_analysis()
    cost = (cost[0] if isinstance(cost, list) else cost) or {}
    xla_flops = float(cost.get("flops", math.nan))
    xla_flops = xla_flops if math.isfinite(xla_flops) else None  # None: the backend reports none (deviceless GPU)
    n = target.count
    peak_flops = target.bf16_flops
    return {
        "target": target.spec, "devices": n, "hosts": target.hosts,
        "device_kind": args_device_kind(args), "memory_per_device": target.memory_bytes,
        "bytes_per_device": {"arguments": mem["argument"], "outputs": mem["output"], "temporaries": mem["temp"],
                             "alias": mem["alias"], "generated_code": mem["generated_code"],
                             "total": mem["bytes_per_device"], "peak": mem["peak"]},
        "flops_per_step": flops, "flops_exact": exact,
        "xla_flops_per_device": xla_flops,
        "step_s_at_40pct": None if peak_flops is None else flops / (n * peak_flops * UTILIZATION),
        "fits": None if target.memory_bytes is None else mem["peak"] <= target.memory_bytes,
        "program_sha256": hashlib.sha256(lowered.as_text().encode()).hexdigest(),
        "lower_s": t1 - t0, "compile_s": t2 - t1,
    }


def args_device_kind(args: Any) -> str:
    import jax

    leaf = jax.tree.leaves(args)[0]
    return next(iter(leaf.sharding.device_set)).device_kind


# ------------------------------------------------------------------------------------------------------------
# Output


def format_plan(res: Mapping[str, Any]) -> str:
    b = res["bytes_per_device"]
    cap = res["memory_per_device"]
    lines = [f"psr plan {res['program']} ({res['method']}) on {res['target']}: {res['devices']} device(s), "
             f"{res['hosts']} host(s), {res['device_kind']}, mesh {res['mesh']}",
             f"  params_trainable {res['params_trainable']:,}  params_frozen {res['params_frozen']:,}",
             "  bytes_per_device  " + "  ".join(f"{k} {v / GiB:.2f} GiB" for k, v in b.items()
                                                if k not in ("alias",)) + f"  (alias {b['alias'] / GiB:.2f} GiB)",
             f"  fits: {'n/a (cpu)' if cap is None else ('yes' if res['fits'] else 'NO')}"
             + ("" if cap is None else f" (peak {b['peak'] / GiB:.2f} of {cap / GiB:.0f} GiB per device)"),
             f"  flops_per_step {res['flops_per_step']:.4g}"
             + ("" if res["flops_exact"] else " (a while loop counted once)")
             + ("" if res["step_s_at_40pct"] is None else f"  step_s_at_40pct {res['step_s_at_40pct']:.3f} s"),
             f"  windows_per_step {res['windows_per_step']}  tokens_per_step {res['tokens_per_step']:,} "
             f"({res['tokens_per_window']} per window)",
             f"  schedule {res['schedule']}",
             "  largest_arrays (per device):"]
    lines += [f"    {r['bytes_per_device'] / GiB:7.3f} GiB  {r['path']}  {r['dtype']}{r['shape']}  {r['sharding']}"
              for r in res["largest_arrays"]]
    lines.append(f"  compile {res['compile_s']:.1f} s (lower {res['lower_s']:.1f} s)")
    return "\n".join(lines)


def no_fit_line(res: Mapping[str, Any]) -> str:
    big = res["largest_arrays"][0]
    b = res["bytes_per_device"]
    return (f"does not fit {res['target']}: peak {b['peak'] / GiB:.2f} GiB per device > "
            f"{res['memory_per_device'] / GiB:.0f} GiB (temporaries {b['temporaries'] / GiB:.2f} GiB); largest buffer "
            f"{big['path']} {big['dtype']}{big['shape']} {big['sharding']}, {big['bytes_per_device'] / GiB:.2f} GiB "
            f"per device (try --mesh, --set frozen_dtype=bfloat16, a smaller data.batch_size or more devices)")


# ------------------------------------------------------------------------------------------------------------
# CLI


def config_of(args: argparse.Namespace) -> Any:
    """The TrainConfig `psr train` resolves from the same flags (psr_train.run.config_from_args)."""
    from psr_train import run as run_lib

    stage = "stage2" if args.program == "serve" else args.program
    ns = argparse.Namespace(preset=args.preset, stage=stage, set=args.set, steps=None, save_every=None, keep=None,
                            log_every=None, eval_every=None, mesh=args.mesh)
    config = run_lib.config_from_args(ns)
    if args.method is not None:
        if stage == "stage1" and args.method != "psr_vla":
            raise PlanError(f"--method {args.method}: Stage 1 pretrains PSR-VLA's encoder only (plan stage2)")
        config = config.replace(method=args.method)
    return config


def _argv_of(args: argparse.Namespace) -> list[str]:
    a = ["plan", args.program, "--preset", args.preset, "--target", args.target]
    for flag in ("method", "mesh", "pi05", "json"):
        if getattr(args, flag) is not None:
            a += [f"--{flag}", str(getattr(args, flag))]
    for s in args.set:
        a += ["--set", s]
    return a


def _rerun_with_cpu_devices(args: argparse.Namespace, n: int) -> int:
    """cpu:N in a process whose CPU backend has another device count: the plan in a child process started
    with N simulated devices (the count is fixed when jax's backend starts)."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*flags, f"--xla_force_host_platform_device_count={n}"])
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.run([sys.executable, "-m", "psr_eval.programs.cli", *_argv_of(args)], env=env).returncode


def _main(args: argparse.Namespace) -> int:
    from psr_train import logs

    target = parse_target(args.target)
    config = config_of(args)
    if target.platform == "cpu":
        import jax

        if len(jax.devices("cpu")) != target.count:
            return _rerun_with_cpu_devices(args, target.count)
    pi05 = None
    if args.pi05 is not None:
        pi05 = pathlib.Path(args.pi05).expanduser()
        if not str(args.pi05).startswith("gs://") and not pi05.is_dir():
            raise PlanError(f"--pi05 {args.pi05}: no such directory")
        if (pi05 / "params").is_dir() and not (pi05 / "_METADATA").exists():
            pi05 = pi05 / "params"  # an openpi checkpoint step directory: its params/ part
    log = logs.say
    if args.program == "serve":
        res = plan_serve(config, target, log=log)
    else:
        res = plan_step(config, target, pi05=pi05, log=log)
    res = {"preset": args.preset, **res, "config": config.to_dict()}
    print(format_plan(res), flush=True)
    if args.json:
        path = pathlib.Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=1, allow_nan=False) + "\n")
    if res["fits"] is False:
        raise NoFitError(no_fit_line(res))
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("plan", help="compile a run for a target (GPU / TPU without one): memory, FLOPs, "
                                           "sharding", description=__doc__.split("\n\n")[0])
    programs = p.add_subparsers(dest="program", required=True)
    for program in PROGRAMS:
        s = programs.add_parser(program, help={"stage1": "the Stage-1 train step", "stage2": "the Stage-2 train step",
                                               "serve": "the served policy (batch 1, Z cached)"}[program])
        s.add_argument("--preset", default="sim_tiny", help=f"{', '.join(cfg_lib.PRESETS)} (default sim_tiny)")
        s.add_argument("--target", required=True,
                       help="cpu:N, gpu:h100xN (N > 8: N/8 hosts), tpu:v5e-N, tpu:v5p-N, tpu:v4-N (N chips)")
        s.add_argument("--method", default=None, help="pi05, forcevla, forcevla2 or psr_vla (default psr_vla)")
        s.add_argument("--mesh", default=None, help="batch=B,fsdp=F (default: every device on fsdp)")
        s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config field, as psr train's --set")
        s.add_argument("--pi05", default=None, help="an openpi params/ directory: its metadata is checked against "
                                                    "the config (no array is read)")
        s.add_argument("--json", default=None, metavar="FILE", help="write the plan as JSON")
        s.set_defaults(func=_main)

