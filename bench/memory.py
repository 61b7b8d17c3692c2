"""Per-device memory of the paper's Stage-1 and Stage-2 train steps and of its serving program, from abstract shapes only.

    python bench/memory.py --preset paper --devices 8 --out FILE [--batch 32] [--variants default,bf16]
                           [--frozen used|all] [--remat | --no-remat] [--stages stage1,stage2,serve]
                           [--targets cpu,gpu]

Each stage's whole train step (loss, gradient w.r.t. the stage's trainable subtree only, AdamW update with
optimizer state for the trainable leaves only: `psr_train.step.make_train_step`, the training program's
own) is lowered and compiled for a simulated D-device mesh (`XLA_FLAGS=--xla_force_host_platform_device_count=D`,
set here before jax is imported) from `jax.ShapeDtypeStruct`s with shardings: nothing is allocated, so
the paper's 4.6 B-parameter model compiles on a laptop. Mesh, parameter / optimizer-state / batch
placement: `psr_jax.sharding` (the project's one rule; all devices on fsdp unless --mesh). The state is
donated, so XLA reuses its buffers for the new state. It is lowered exactly as `psr train` lowers it:
explicit in/out shardings, no mesh context.

Variants (`--variants`), each the training config `psr train --preset paper` builds (`psr_train.config`)
with the preset's PSR-VLA sizes:
    default  the config's own defaults: frozen leaves float32 (`frozen_dtype`), pi0.5 activations bfloat16
             (`pi05.dtype`, openpi's), PSR encoder activations float32 (`psr.dtype`)
    bf16     `--set frozen_dtype=bfloat16 --set pi05.dtype=bfloat16 --set psr.dtype=bfloat16`
Trained leaves keep float32 masters (and float32 Adam moments) in both.

Reported per device, from the compiled program's `memory_analysis()`:
    bytes_per_device = argument + output + temp - alias
(arguments = trainable parameters + optimizer state + frozen parameters + batch, unused ones included:
`keep_unused=True`, since a training program holds whatever it passes; outputs = the new state + metrics;
alias = outputs written into donated argument buffers). Keys `stage1_bytes_per_device` and
`stage2_bytes_per_device` (the default variant; ints) and `..._bf16` (the bf16 variant), the breakdowns
under `variants/<variant>/<stage>`.

`serve` (one device only): the served policy's `sample_actions` program (`psr_train.policy.make_sample_fn`:
Z and the injection K/V computed once per call, 10 flow steps), batch 1, parameters without the decoder,
in float32 (default; key `serve_bytes_<preset>`) and as a bf16 policy runs it (`load_policy`: bfloat16
parameters and activations; key `serve_bytes_<preset>_bf16`).

Compilers (`--targets`, for every program):
    cpu  (default) XLA's CPU compiler on D simulated devices. It has no bfloat16 arithmetic: its
         float-normalization pass computes bf16 ops in float32, and while-loop-invariant code motion
         then hoists the float32 convert of every stacked (scanned) bf16 weight out of the layer and
         flow-step loops, so a bf16 serving program holds a float32 copy of nearly all weights.
         `f32_param_copy_bytes` (serve rows) sums those copies: entry-level converts of a whole bf16
         parameter to float32 in the optimized HLO.
    gpu  the same programs compiled by XLA's GPU compiler for D H100s (deviceless: `jax.experimental.
         topologies` with `psr_train.targets.H100_TARGET`, no GPU needed; JAX's CUDA plugin must be installed,
         `pip install "jax-cuda12-plugin[with-cuda]==<jax version>"`, not a project dependency), with
         `GPU_COMPILER_OPTIONS`. Keys and rows get a `_gpu` suffix (`serve_bytes_<preset>_bf16_gpu`,
         `stage1_bytes_per_device_gpu`, rows `serve_gpu`, ...).

What each stage holds (paper Sec. III-D; `psr_jax.partition`):
    Stage 1  trainable PSR encoder + decoder (float32 masters, Adam moments); frozen pi0.5 in `frozen_dtype`,
             `--frozen used` (default) passes only what Stage 1 reads (SigLIP, `partition.frozen_used`),
             `--frozen all` the whole pi0.5 (the naive split, for the "before" numbers).
    Stage 2  trainable pi0.5 + encoder + injection (float32 masters, Adam moments); the decoder is not loaded.

Goals (issues 8, 18): Stage 2 on D = 8 within 20 GiB per device, Stage 1 on D = 1 within 36 GiB, the bf16
policy served on one device within 14 GiB (a 16 GB card with headroom; marked for both compilers). The
printed table marks each.
Compile times are printed before/after each compile (minutes at `paper` size on a loaded 2-core machine);
check `uptime` first: they are not benchmarks.
"""

from __future__ import annotations

import os
import sys


def _early_devices(argv: list[str]) -> int:
    """--devices D (before argparse, so XLA_FLAGS is set before jax's first import)."""
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--devices="):
            return int(a.split("=", 1)[1])
    return 1


if __name__ == "__main__":
    if "jax" in sys.modules:
        raise SystemExit("bench/memory.py: run it as a script (it sets XLA_FLAGS before jax is imported)")
    _flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    _flags.append(f"--xla_force_host_platform_device_count={_early_devices(sys.argv[1:])}")
    os.environ["XLA_FLAGS"] = " ".join(_flags)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Mapping  # noqa: E402
from typing import Any  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from psr_train import config as cfg_lib  # noqa: E402
from psr_train import step as step_lib  # noqa: E402
from psr_train.config import OptimizerConfig  # noqa: E402
from psr_train.plan import abstract_batch  # noqa: E402  (shared with psr plan)
from psr_train.policy import make_sample_fn, run_config, served_params  # noqa: E402
from psr_train.targets import GPU_COMPILER_OPTIONS, H100_TARGET, GpuTargetError, gpu_devices, memory_of  # noqa: E402, F401

from openpi_bridge.errors import EXPECTED_ERRORS, one_line  # noqa: E402
from psr_jax import partition  # noqa: E402
from psr_jax import sharding as sh  # noqa: E402
from psr_jax.model_inputs import model_inputs  # noqa: E402
from psr_jax.psr_vla import PSRVLA, PSRVLAConfig, config_from_dict, config_to_dict, vla_preset  # noqa: E402

GiB = 2**30
GOALS_GIB: Mapping[tuple[str, str, int], float] = {
    ("stage2", "default", 8): 20.0, ("stage1", "default", 1): 36.0, ("serve", "bf16", 1): 14.0}
VARIANTS: Mapping[str, tuple[str, ...]] = {  # `--set` items on the training preset
    "default": (),
    "bf16": ("frozen_dtype=bfloat16", "pi05.dtype=bfloat16", "psr.dtype=bfloat16"),
}
SERVE_FLOW_STEPS = 10  # openpi's default Euler steps (TrainConfig.eval_flow_steps)
TARGETS = ("cpu", "gpu")
PAPER_BATCH = 32  # paper Sec. IV-A
Params = dict[str, Any]


# ------------------------------------------------------------------------------------------------------------
# The step: the training programs' own (psr_train.step: the loss functions, the state, the jitted step with
# explicit shardings and a donated state), so the bench measures exactly what `psr train` runs.

make_loss_fns = step_lib.make_loss_fns
TrainState = step_lib.TrainState


def paper_optimizer() -> optax.GradientTransformation:
    """The paper's recipe (AdamW, 5k warmup to 2e-5, cosine to 2e-6, clip 1.0): psr_train.config's defaults."""
    return OptimizerConfig().make()


# ------------------------------------------------------------------------------------------------------------
# Abstract inputs (the batch: psr_train.plan.abstract_batch)


def _cast(tree: Any, dtype: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                        tree)


def _with_shardings(tree: Any, shardings: Any) -> Any:
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def nbytes(tree: Any) -> int:
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def count(tree: Any) -> int:
    return sum(math.prod(x.shape) for x in jax.tree.leaves(tree))


def stage_trees(model: PSRVLA, stage: str, *, frozen_dtype: Any, frozen: str) -> tuple[Params, Params]:
    """(trainable, frozen) abstract subtrees: float32 trainable masters; the frozen part in `frozen_dtype`,
    narrowed to what the stage reads unless `frozen == "all"` (Stage 2 never holds the decoder)."""
    params = model.abstract_params()
    trainable, rest = partition.split(params, stage)
    if stage == "stage2" or frozen == "used":
        rest = partition.frozen_used(rest, stage)
    else:
        rest = {k: v for k, v in rest.items() if k in partition.PI05_KEYS}  # pi0.5 whole; no injection
    return _cast(trainable, jnp.float32), _cast(rest, frozen_dtype)


# ------------------------------------------------------------------------------------------------------------
# Lower, compile, measure (per-device bytes: psr_train.targets.memory_of)


def step_memory(model: PSRVLA, stage: str, mesh: jax.sharding.Mesh, *, batch_size: int, frozen_dtype: Any,
                frozen: str, min_size: int = sh.DEFAULT_MIN_SIZE, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Lower + compile `stage`'s train step on `mesh` from abstract shapes; memory_analysis() per device.
    A mesh of `gpu_target_devices` compiles it with XLA's GPU compiler."""
    sh.check_batch_divisible(batch_size, mesh)
    optimizer = paper_optimizer()
    trainable, frozen_tree = stage_trees(model, stage, frozen_dtype=frozen_dtype, frozen=frozen)
    rng = jax.ShapeDtypeStruct(jax.random.key_data(jax.random.key(0)).shape, jnp.uint32)
    state = jax.eval_shape(lambda t, r: TrainState(step=jnp.zeros((), jnp.int32), trainable=t,
                                                   opt_state=optimizer.init(t), rng=r), trainable, rng)
    batch = abstract_batch(model.config, batch_size, stage)
    state_sh = sh.param_shardings(state, mesh, min_size)
    frozen_sh = sh.param_shardings(frozen_tree, mesh, min_size)
    batch_sh = sh.batch_shardings(batch, mesh)
    step = step_lib.make_train_step(make_loss_fns(model)[stage], optimizer, OptimizerConfig().schedule(),
                                    rng_impl="threefry2x32", mesh=mesh, state_sharding=state_sh,
                                    frozen_sharding=frozen_sh, batch_sharding=batch_sh,
                                    keep_unused=True)  # a frozen leaf the step ignores still sits on the device
    args = (_with_shardings(state, state_sh), _with_shardings(frozen_tree, frozen_sh), _with_shardings(batch, batch_sh))
    d = mesh.devices.size
    log(f"lowering the {stage} step ({count(trainable) / 1e9:.3f} B trainable, {count(frozen_tree) / 1e9:.3f} B frozen "
        f"parameters, batch {batch_size}) on {d} device(s) ...")
    t0 = time.perf_counter()
    lowered = step.lower(*args)  # as psr train lowers it: explicit shardings, no mesh context
    t1 = time.perf_counter()
    log(f"  lowered in {t1 - t0:.1f} s; compiling the {stage} step (tens of seconds at paper size) ...")
    gpu = mesh.devices.flat[0].platform != "cpu"
    compiled = lowered.compile(dict(GPU_COMPILER_OPTIONS) if gpu else None)
    t2 = time.perf_counter()
    log(f"  compiled in {t2 - t1:.1f} s")
    mem = memory_of(compiled)
    per_device = mem.pop("bytes_per_device")
    opt_leaves = [x for x in jax.tree.leaves(state.opt_state) if jnp.issubdtype(x.dtype, jnp.floating)]
    return {
        "bytes_per_device": per_device,
        "gib_per_device": per_device / GiB,
        **{f"{k}_bytes": v for k, v in mem.items()},
        "trainable_params": count(trainable),
        "frozen_params": count(frozen_tree),
        "frozen_top_keys": sorted(frozen_tree),
        "trainable_bytes": nbytes(trainable),
        "optimizer_state_bytes": nbytes(state.opt_state),
        "optimizer_state_is_two_moments": sum(math.prod(x.shape) for x in opt_leaves) == 2 * count(trainable),
        "frozen_bytes": nbytes(frozen_tree),
        "batch_bytes": nbytes(batch),
        "lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "compiler": _compiler(mesh.devices.flat[0]),
    }


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def training_config(preset: str, stage: str, variant: str, *, remat: bool = True) -> cfg_lib.TrainConfig:
    """The TrainConfig `psr train --preset paper` builds for `stage`, with the sizes of the PSR-VLA preset
    `preset` and the variant's `--set` items: the dtypes the bench lowers with are the training's."""
    vc = vla_preset(preset)
    config = cfg_lib.preset("paper", stage).replace(pi05=vc.pi05, psr=vc.psr, injection=vc.injection, remat=remat)
    return cfg_lib.apply_overrides(config, VARIANTS[variant])


def gpu_target_devices(count: int) -> list[Any]:
    """`count` deviceless H100s on one host (psr_train.targets.gpu_devices): XLA's GPU compiler, no GPU."""
    return gpu_devices(count, what="--targets gpu")


def _compiler(device: Any) -> str:
    return "cpu" if device.platform == "cpu" else f"gpu ({device.device_kind}, deviceless)"


_HLO_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%(\S+) = (\w+)\[([\d,]*)\]\S* ([\w-]+)\((.*)$")


def _hlo_computations(hlo_text: str) -> dict[str, list[tuple[str, str, tuple[int, ...], str, str]]]:
    """Optimized HLO text -> {computation name ("ENTRY" for the entry): [(name, dtype, dims, opcode, rest)]},
    array-shaped instructions only."""
    out: dict[str, list] = {}
    current: list | None = None
    for line in hlo_text.splitlines():
        if current is None:
            if line.endswith("{") and not line.startswith((" ", "HloModule")):
                head = line.split(" ", 2)
                name = "ENTRY" if head[0] == "ENTRY" else head[0].lstrip("%")
                current = out.setdefault(name, [])
        elif line.strip() == "}":
            current = None
        elif m := _HLO_INSTRUCTION.match(line):
            dims = tuple(int(d) for d in m.group(3).split(",") if d)
            current.append((m.group(1), m.group(2), dims, m.group(4), m.group(5)))
    return out


def f32_param_copy_bytes(hlo_text: str) -> int:
    """Bytes of the float32 copies of whole bfloat16 parameters in an optimized program: entry-level
    instructions (a convert, or a fusion whose body is only a convert) that turn one bf16 entry parameter
    into an f32 array of its shape. XLA's CPU compiler makes them (see the module docstring); a compiler
    with bf16 arithmetic has none."""
    comps = _hlo_computations(hlo_text)
    pure_converts = {name for name, body in comps.items()
                     if [op for *_, op, _ in body] == ["parameter", "convert"]}
    entry = comps.get("ENTRY", [])
    bf16_params = {name: dims for name, dtype, dims, op, _ in entry if op == "parameter" and dtype == "bf16"}
    total = 0
    for _, dtype, dims, op, rest in entry:
        operands = re.findall(r"%([^\s,()]+)", rest.split(")", 1)[0])
        if dtype != "f32" or len(operands) != 1 or bf16_params.get(operands[0]) != dims:
            continue
        called = re.search(r"calls=%([^\s,]+)", rest)
        if op == "convert" or (op == "fusion" and called and called.group(1) in pure_converts):
            total += 4 * math.prod(dims)
    return total


def serve_memory(config: PSRVLAConfig, dtype: str, *, target: str = "cpu",
                 log: Callable[[str], None] = print) -> dict[str, Any]:
    """Lower + compile the served policy's sampling program (batch 1, one device) from abstract shapes,
    as `load_policy` runs a policy of `dtype`, with XLA's `target` compiler ("cpu", or "gpu": a
    deviceless H100 of `gpu_target_devices`); memory_analysis() per device."""
    config = config_from_dict(run_config(config_to_dict(config), dtype))
    model = PSRVLA(config, remat=False)  # load_policy's model (no remat: nothing is differentiated)
    params = _cast(served_params(model.abstract_params()), jnp.dtype(dtype))
    batch = {k: v for k, v in abstract_batch(config, 1, "stage2").items()
             if k not in ("actions", "action_mask", "action_pad_mask")}
    obs, sensors = model_inputs(batch)
    rng = jax.eval_shape(lambda: jax.random.key(0))
    args = (params, rng, obs, sensors)
    device = None
    if target == "gpu":
        device = gpu_target_devices(1)[0]
        on_device = jax.sharding.SingleDeviceSharding(device)
        args = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=on_device), args)
    sample = make_sample_fn(model, SERVE_FLOW_STEPS)
    log(f"lowering the serving program ({count(params) / 1e9:.3f} B parameters in {dtype}, batch 1) for "
        f"{'the CPU' if device is None else device.device_kind} ...")
    t0 = time.perf_counter()
    traced = sample.trace(*args)
    lowered = traced.lower() if device is None else traced.lower(lowering_platforms=("cuda",))
    t1 = time.perf_counter()
    log(f"  lowered in {t1 - t0:.1f} s; compiling it ...")
    compiled = lowered.compile(None if device is None else dict(GPU_COMPILER_OPTIONS))
    t2 = time.perf_counter()
    log(f"  compiled in {t2 - t1:.1f} s")
    mem = memory_of(compiled)
    per_device = mem.pop("bytes_per_device")
    row = {"bytes_per_device": per_device, "gib_per_device": per_device / GiB,
           **{f"{k}_bytes": v for k, v in mem.items()}, "params": count(params), "params_bytes": nbytes(params),
           "param_dtype": dtype, "compute_dtype": {"pi05": config.pi05.dtype, "psr": config.psr.dtype},
           "flow_steps": SERVE_FLOW_STEPS, "cache_z": True, "lower_s": t1 - t0, "compile_s": t2 - t1,
           "compiler": "cpu" if device is None else _compiler(device)}
    if device is None:
        row["f32_param_copy_bytes"] = f32_param_copy_bytes(compiled.as_text())
    return row


def _key(stage: str, variant: str, preset: str, target: str = "cpu") -> str:
    suffix = ("" if variant == "default" else f"_{variant}") + ("" if target == "cpu" else f"_{target}")
    if stage == "serve":
        return f"serve_bytes_{preset}{suffix}"
    return f"{stage}_bytes_per_device{suffix}"


def run(preset: str, devices: int, *, batch_size: int = PAPER_BATCH, variants: tuple[str, ...] = ("default", "bf16"),
        frozen: str = "used", remat: bool = True, mesh_spec: str | None = None,
        stages: tuple[str, ...] = ("stage1", "stage2", "serve"), targets: tuple[str, ...] = ("cpu",),
        log: Callable[[str], None] = print) -> dict[str, Any]:
    if len(jax.devices()) != devices:
        raise sh.MeshSpecError(f"--devices {devices}: jax sees {len(jax.devices())} devices (XLA_FLAGS must be set "
                               "before jax is imported: run bench/memory.py as a script)")
    unknown = (sorted(set(variants) - set(VARIANTS)) + sorted(set(stages) - {"stage1", "stage2", "serve"})
               + sorted(set(targets) - set(TARGETS)))
    if unknown:
        raise SystemExit(f"bench/memory.py: unknown variants/stages/targets {unknown}")
    mesh = sh.make_mesh(mesh_spec)
    out: dict[str, Any] = {
        "preset": preset, "devices": devices, "mesh": dict(mesh.shape), "batch_size": batch_size, "frozen": frozen,
        "remat": remat, "platform": jax.devices()[0].platform, "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "load_before": _load(), "variants": {},
    }
    meshes = {"cpu": mesh}
    if "gpu" in targets:  # a missing plugin fails here, before the first compile
        meshes["gpu"] = sh.make_mesh(mesh_spec, devices=gpu_target_devices(devices))
    programs = [(s, t) for s in stages for t in targets]
    for variant in variants:
        rows: dict[str, Any] = {}
        for stage, target in programs:
            if stage == "serve":
                if devices != 1:
                    continue  # the serving program runs on one device
                tc = training_config(preset, "stage2", variant)
                r = serve_memory(tc.model, "bfloat16" if variant == "bf16" else "float32", target=target, log=log)
            else:
                tc = training_config(preset, stage, variant, remat=remat)
                r = step_memory(PSRVLA(tc.model, remat=tc.remat), stage, meshes[target], batch_size=batch_size,
                                frozen_dtype=jnp.dtype(tc.frozen_dtype), frozen=frozen, log=log)
                r.update(frozen_dtype=tc.frozen_dtype, compute_dtype={"pi05": tc.pi05.dtype, "psr": tc.psr.dtype})
            goal = GOALS_GIB.get((stage, variant, devices))
            r["goal_gib"] = goal
            r["meets_goal"] = None if goal is None else r["bytes_per_device"] <= goal * GiB
            program = stage if target == "cpu" else f"{stage}_{target}"
            rows[program] = r
            out[_key(stage, variant, preset, target)] = r["bytes_per_device"]
            log(f"  {variant} {program}: {r['gib_per_device']:.2f} GiB per device")
        out["variants"][variant] = rows
    out["load_after"] = _load()
    return out


def format_table(res: Mapping[str, Any]) -> str:
    lines = [f"preset {res['preset']}, {res['devices']} device(s) (mesh {res['mesh']}), batch {res['batch_size']} "
             f"(serve: 1), frozen {res['frozen']}, remat {res['remat']}; XLA's CPU compiler unless _gpu",
             f"{'variant':<8} {'program':<10} {'GiB/dev':>8} {'args':>7} {'out':>7} {'temp':>7} {'alias':>7} "
             f"{'compile s':>9}  dtypes (frozen / pi05 act / psr act; serve: params)  goal"]
    notes = []
    for variant, rows in res["variants"].items():
        for stage, r in rows.items():
            goal = "-" if r["goal_gib"] is None else f"{r['goal_gib']:.0f} GiB: {'met' if r['meets_goal'] else 'MISSED'}"
            c = r["compute_dtype"]
            serve = stage.startswith("serve")
            dtypes = (r["param_dtype"] if serve else r["frozen_dtype"]) + f" / {c['pi05']} / {c['psr']}"
            lines.append(f"{variant:<8} {stage:<10} {r['gib_per_device']:8.2f} " + " ".join(
                f"{r[f'{k}_bytes'] / GiB:7.2f}" for k in ("argument", "output", "temp", "alias")) +
                f" {r['compile_s']:9.1f}  {dtypes:<40}  {goal}")
            if r.get("f32_param_copy_bytes"):
                notes.append(f"{variant} {stage}: {r['f32_param_copy_bytes'] / GiB:.2f} GiB of the temporaries are "
                             "float32 copies of whole bfloat16 parameters (the CPU compiler's, see the docstring)")
    lines += notes
    lines.append(f"load average before {res['load_before']}, after {res['load_after']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench/memory.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper", help="PSR-VLA preset (psr_jax.psr_vla: paper, mid, dummy)")
    ap.add_argument("--devices", type=int, default=1, help="simulated CPU devices D (XLA_FLAGS is set from it)")
    ap.add_argument("--mesh", default=None, help="batch=B,fsdp=F (default: all devices on fsdp)")
    ap.add_argument("--batch", type=int, default=PAPER_BATCH, help=f"global batch (paper: {PAPER_BATCH})")
    ap.add_argument("--variants", default="default,bf16", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--frozen", default="used", choices=("used", "all"),
                    help="Stage 1's frozen pi0.5: only what it reads (SigLIP) or all of it")
    ap.add_argument("--remat", action=argparse.BooleanOptionalAction, default=True,
                    help="recompute pi0.5's layers in the backward pass (openpi's nothing_saveable)")
    ap.add_argument("--stages", default="stage1,stage2,serve", help="programs: stage1, stage2, serve (D = 1 only)")
    ap.add_argument("--targets", default="cpu",
                    help="XLA compilers: cpu (D simulated devices), gpu (D deviceless H100s; needs JAX's CUDA plugin)")
    ap.add_argument("--out", default=None, help="JSON file for the result")
    args = ap.parse_args(argv)
    split = lambda text: tuple(x.strip() for x in text.split(",") if x.strip())  # noqa: E731
    try:
        res = run(args.preset, args.devices, batch_size=args.batch, variants=split(args.variants), frozen=args.frozen,
                  remat=args.remat, mesh_spec=args.mesh, stages=split(args.stages),
                  targets=split(args.targets), log=lambda s: print(s, file=sys.stderr, flush=True))
    except EXPECTED_ERRORS as err:
        print(f"bench/memory.py: {one_line(err)}", file=sys.stderr)
        return 2
    print(format_table(res))
    if args.out:
        path = pathlib.Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(res, indent=2, default=lambda x: np.asarray(x).tolist()) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
