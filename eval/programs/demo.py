"""`psr demo`: the main job, composed of the real programs on the `sim` preset, on a CPU in minutes.

    psr demo [--out DIR] [--preset sim|sim_tiny|smoke] [--episodes N] [--data-seed S] [--steps-stage1 N]
             [--steps-stage2 N] [--eval-episodes N] [--replan-interval R] [--ensemble-decay M]
             [--set1 KEY=VALUE ...] [--set2 KEY=VALUE ...]

  1 data         psr sim generate --task T --episodes N --out DIR/dataset --inject-noise S (DART; train /
                 held-out split by episode)
  2 Stage 1      psr train stage1 --preset sim --data DIR/dataset --out DIR/stage1   (pi0.5 frozen, Eq. (1))
  3 Stage 2      psr train stage2 --preset sim --init DIR/stage1 --out DIR/stage2    (flow matching)
  4 held-out     the programs' own evaluations (DIR/stage*/metrics.jsonl, `eval/` rows at step 0 = untrained
                 and at the last step): Stage-1 MSE per target next to persistence, Stage-2 action MSE/L1
                 next to the untrained model (= pi0.5 alone: the injections start at zero) and the zero action
  5 closed loop  psr sim eval --task T --policy DIR/stage2/policy (the saved policy) on --eval-episodes
                 episodes (10; seeds eval_seed + i = 1000 + i, outside the training seeds and `psr reproduce`'s
                 50000 + i), replanning every R steps, with temporal ensembling if --ensemble-decay is given
  6 no touch     the same closed loop with --knockout ft,effort (`psr_train.knockout.TOUCH`: both F/T streams
                 and the efforts stuck at their first-step, pre-contact values): what touch is worth to it

Each step is the `psr` command itself (`psr_eval.programs.cli.main` with its argv, in this process), so the
demo is exactly what a user would type; DIR/summary.json gathers the numbers (stage1.heldout.<target>.mse and
.persistence_mse, stage2.heldout_actions.{untrained,trained,zero_action}, closed_loop.{successes,episodes},
closed_loop.knockout_touch.{successes,episodes}) and a table is printed.
Every size and rate is a `DemoConfig` field (presets `sim` = default, `sim_tiny`, `smoke`), and `--set1` / `--set2` reach
every field of the two stages' TrainConfig.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import platform
import shlex
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

from psr_train.config import EMBEDDED_PI05 as DEFAULT_FIXTURE  # the sim_tiny presets' openpi checkpoint
from psr_train.knockout import TOUCH
from psr_train.run_files import METRICS, POLICY

from openpi_bridge.errors import lookup
from psr_jax.cli_types import nonnegative_float, nonnegative_int, positive_int

DEFAULT_OUT = "runs/demo"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Everything the demo does, sized for 2 CPU cores; `smoke` shrinks it for tests."""

    task: str = "plug_insertion"
    # The training preset of both stages (`psr train --preset`): `sim` draws a CPU-sized pi0.5 in openpi's
    # layout from its pi05_seed (native 64 px cameras, 16 tokens each); `sim_tiny` loads the embedded test
    # checkpoint (--fixture) and upsamples every camera to 224 px.
    train_preset: str = "sim"
    episodes: int = 100  # expert demonstrations generated (100: 80 train, 20 held out)
    heldout_fraction: float = 0.2  # per task, by whole episodes
    image_size: int = 64  # camera pixels in the dataset
    data_seed: int = 0  # demonstration i uses seed data_seed + i
    action_space: str = "joint"  # psr sim generate --action-space
    # DART (`psr sim generate --inject-noise`): the expert executes its action plus N(0, sigma^2) on the arm
    # channels, one draw per 10 steps, and the clean action is recorded, so the data shows recoveries from
    # the errors a learned policy makes. 5 mrad: no demonstration failed in 120 (seeds 0-119).
    inject_noise: float | None = 0.005
    steps_stage1: int = 1000
    steps_stage2: int = 1000  # held-out action MSE stops improving after ~500 (README, "The sim recipe")
    # Extra `--set KEY=VALUE` of each stage on top of the training preset: learning rates, schedule, batch,
    # PSR sizes, e.g. ("optimizer.peak_lr=1e-3", "psr.decoder.residual=true"). The `sim` preset's own rates
    # (Stage 1 1e-3, Stage 2 3e-4, both cosine to a tenth after 100 warmup steps) are the measured ones
    # (README, "The sim recipe").
    set_stage1: tuple[str, ...] = ()
    set_stage2: tuple[str, ...] = ()
    eval_batches: int = 4  # Stage-2 held-out batches of the preset's batch size per evaluation (sim: 128 windows)
    eval_batches_stage1: int = 8  # Stage-1 held-out batches (cheap; sim: 256 windows)
    eval_episodes: int = 10  # closed-loop episodes of the saved policy (issue 17: >= 10)
    replan_interval: int = 5
    ensemble_decay: float | None = None  # closed loop: temporal ensembling's m (psr_train.temporal_ensemble); None off
    eval_seed: int = 1000  # closed-loop episode i uses eval_seed + i (not a training seed)
    eval_max_steps: int | None = None  # None: the task's own limit

    def __post_init__(self) -> None:
        for name in ("episodes", "image_size", "steps_stage1", "steps_stage2", "eval_batches", "eval_batches_stage1",
                     "eval_episodes", "replan_interval"):
            if getattr(self, name) < 1:
                raise ValueError(f"DemoConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.train_preset not in TRAIN_PRESETS:
            raise ValueError(f"DemoConfig.train_preset must be one of {TRAIN_PRESETS}, got {self.train_preset!r}")
        if self.inject_noise is not None and not (math.isfinite(self.inject_noise) and self.inject_noise > 0):
            raise ValueError(f"DemoConfig.inject_noise must be > 0 or None, got {self.inject_noise}")
        held = int(math.floor(self.episodes * self.heldout_fraction + 0.5))
        if not 1 <= held < self.episodes:
            raise ValueError(f"DemoConfig: heldout_fraction {self.heldout_fraction} of {self.episodes} episodes holds "
                             f"out {held}; need at least 1 held-out and 1 training episode")

    def replace(self, **changes: Any) -> DemoConfig:
        return dataclasses.replace(self, **changes)


TRAIN_PRESETS: tuple[str, ...] = ("sim", "sim_tiny")  # the training presets a demo can run on


def _sim_tiny() -> DemoConfig:
    """The demo before the `sim` preset (kept for comparison): the embedded test pi0.5, cameras upsampled to
    224 px, 24 clean demonstrations, a few hundred steps at 3.4 s each.
    Stage 1: the residual heads (F/T and effort predict the change from the last observed frame, identity =
    persistence at init) plus their learned history filter (psr_jax DecoderConfig.residual, .history_filter;
    head parameterization only, the targets are the paper's); Stage 2 repeats the two so that its --init reads
    the Stage-1 decoder of the same shapes. Measured (24 episodes, 300 steps at 3e-4, 128 held-out windows):
    held-out MSE / persistence F/T 0.88, effort 0.68, displacement 0.77.
    Stage 2: the embedded pi0.5 is a random init whose width-32 action expert must first learn to pass x_t
    through; at 1e-3 it had not after 80 steps, at 1e-2 the loss falls from step ~40 on (held-out action MSE
    1.06 / 0.64 / 0.46 at steps 40 / 80 / 120 of a 120-step cosine), so 160 steps."""
    decoder = ("psr.decoder.residual=true", "psr.decoder.history_filter=true")
    return DemoConfig(train_preset="sim_tiny", episodes=24, heldout_fraction=0.25, inject_noise=None,
                      steps_stage1=300, steps_stage2=160, eval_batches=8, eval_batches_stage1=16,
                      set_stage1=("optimizer.peak_lr=3e-4", "optimizer.decay_lr=3e-5", "optimizer.warmup_steps=20",
                                  *decoder),
                      set_stage2=("optimizer.peak_lr=1e-2", "optimizer.decay_lr=1e-3", "optimizer.warmup_steps=10",
                                  *decoder))


PRESETS: Mapping[str, Callable[[], DemoConfig]] = {
    "sim": DemoConfig,
    "sim_tiny": _sim_tiny,
    # Seconds of training for tests: every stage runs with a few steps.
    "smoke": lambda: _sim_tiny().replace(episodes=4, image_size=32, steps_stage1=3, steps_stage2=2, eval_batches=1,
                                         eval_batches_stage1=1, eval_episodes=1, eval_max_steps=10,
                                         set_stage1=("data.prefetch=0", "optimizer.warmup_steps=1"),
                                         set_stage2=("data.prefetch=0", "optimizer.warmup_steps=1",
                                                     "eval_flow_steps=2")),
}
PRESETS = {**PRESETS, "default": PRESETS["sim"]}


def demo_preset(name: str, **overrides: Any) -> DemoConfig:
    return lookup(PRESETS, name, "demo preset")().replace(**overrides)


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return math.nan


def read_metrics(run_dir: pathlib.Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(training rows, evaluation rows) of a run's metrics.jsonl."""
    rows = [json.loads(line) for line in (run_dir / METRICS).read_text().splitlines() if line.strip()]
    evals = [r for r in rows if any(k.startswith("eval/") for k in r)]
    return [r for r in rows if "loss" in r], evals


def stage_argv(stage: str, c: DemoConfig, out: pathlib.Path, fixture: pathlib.Path) -> list[str]:
    """The `psr train ...` command line of one stage."""
    steps = c.steps_stage1 if stage == "stage1" else c.steps_stage2
    eval_batches = c.eval_batches_stage1 if stage == "stage1" else c.eval_batches
    # `sim` draws its pi0.5 from the preset's pi05_seed (Stage 1 saves it, Stage 2's --init reads it).
    pi05 = ["--pi05", str(fixture / "params")] if c.train_preset == "sim_tiny" else []
    argv = ["train", stage, "--preset", c.train_preset, "--data", str(out / "dataset"), *pi05,
            "--out", str(out / stage), "--steps", str(steps), "--fresh", "--eval-every", "0",
            "--save-every", str(steps), "--set", f"data.eval_batches={eval_batches}",
            "--set", f"optimizer.decay_steps={max(steps, 2)}"]
    if stage == "stage2":
        argv += ["--init", str(out / "stage1")]
    for item in (c.set_stage1 if stage == "stage1" else c.set_stage2):
        argv += ["--set", item]
    return argv


def data_argv(c: DemoConfig, out: pathlib.Path) -> list[str]:
    """The `psr sim generate ...` command line of the demonstrations."""
    argv = ["sim", "generate", "--task", c.task, "--episodes", str(c.episodes), "--out", str(out / "dataset"),
            "--seed", str(c.data_seed), "--image-size", str(c.image_size), "--heldout-fraction", str(c.heldout_fraction),
            "--action-space", c.action_space, "--overwrite"]
    if c.inject_noise is not None:
        argv += ["--inject-noise", repr(c.inject_noise)]
    return argv


def closed_loop_argv(c: DemoConfig, policy_dir: pathlib.Path) -> list[str]:
    """The `psr sim eval ...` command line of the closed loop (without --out)."""
    argv = ["sim", "eval", "--task", c.task, "--policy", str(policy_dir), "--episodes", str(c.eval_episodes),
            "--seed", str(c.eval_seed), "--replan-interval", str(c.replan_interval), "--image-size", str(c.image_size)]
    if c.eval_max_steps is not None:
        argv += ["--max-steps", str(c.eval_max_steps)]
    if c.ensemble_decay is not None:
        argv += ["--ensemble-decay", repr(c.ensemble_decay)]
    return argv


def run_demo(config: DemoConfig, out_dir: str | os.PathLike = DEFAULT_OUT, *,
             fixture: str | os.PathLike = DEFAULT_FIXTURE, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Runs the five steps (module docstring) and writes `out_dir/summary.json`; returns the summary."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from psr_eval.programs.cli import main as psr

    c = config
    wall0 = time.perf_counter()
    out = pathlib.Path(out_dir).expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    fixture = pathlib.Path(fixture).expanduser().resolve()
    if not (fixture / "params").is_dir():  # checked for every preset: a wrong --fixture is a mistake to report
        raise FileNotFoundError(f"openpi checkpoint not found at {fixture} (needs params/); pass --fixture")
    stages: dict[str, dict[str, Any]] = {}
    commands: dict[str, str] = {}

    def run(name: str, argv: list[str]) -> None:
        commands[name] = shlex.join(["psr", *argv])
        log(f"\n[{len(stages) + 1}] {name}: {commands[name]}   (load average {_load():.2f})")
        t0, load0 = time.perf_counter(), _load()
        rc = psr(argv)
        if rc != 0:
            raise RuntimeError(f"step {name!r} failed (exit {rc}): {commands[name]}")
        stages[name] = {"wall_s": time.perf_counter() - t0, "load_avg_1m": [load0, _load()]}
        log(f"    -> {stages[name]['wall_s']:.1f} s")

    run("data", data_argv(c, out))
    run("stage1", stage_argv("stage1", c, out, fixture))
    run("stage2", stage_argv("stage2", c, out, fixture))
    policy_dir = out / "stage2" / POLICY
    eval_argv = closed_loop_argv(c, policy_dir)
    run("closed_loop", [*eval_argv, "--out", str(out / "closed_loop.json")])
    run("closed_loop_knockout", [*knockout_argv(eval_argv), "--out", str(out / "closed_loop_knockout.json")])

    # ---------------------------------------------------------------- the numbers
    from psr_jax.data.rlds import RLDSDataset

    ds = RLDSDataset(out / "dataset")
    train1, evals1 = read_metrics(out / "stage1")
    train2, evals2 = read_metrics(out / "stage2")
    before1, after1 = evals1[0], evals1[-1]
    heldout1 = {k: {"mse": after1[f"eval/{k}/mse"], "persistence_mse": after1[f"eval/{k}/persistence_mse"],
                    "ratio": after1[f"eval/{k}/ratio"], "untrained_mse": before1[f"eval/{k}/mse"],
                    "count": after1[f"eval/{k}/count"]} for k in ("ft", "effort", "displacement")}
    before2, after2 = evals2[0], evals2[-1]

    def actions(row, prefix="eval/action"):
        return {"mse": row[f"{prefix}_mse"], "l1": row[f"{prefix}_l1"], "count": row["eval/count"]}

    closed = json.loads((out / "closed_loop.json").read_text())
    closed_knockout = json.loads((out / "closed_loop_knockout.json").read_text())
    summary: dict[str, Any] = {
        "config": dataclasses.asdict(c),
        "environment": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                        "fixture": str(fixture) if c.train_preset == "sim_tiny" else None},
        "commands": commands,
        "data": {"dir": str(out / "dataset"), "episodes": {s: len(ds.entries(s)) for s in ds.splits}},
        "stage1": {"run_dir": str(out / "stage1"), "steps": train1[-1]["step"], "first_loss": train1[0]["loss"],
                   "final_loss": train1[-1]["loss"], "loss": [r["loss"] for r in train1],
                   "steps_per_s": train1[-1]["steps_per_s"], "heldout": heldout1},
        "stage2": {"run_dir": str(out / "stage2"), "steps": train2[-1]["step"], "first_loss": train2[0]["loss"],
                   "final_loss": train2[-1]["loss"], "loss": [r["loss"] for r in train2],
                   "steps_per_s": train2[-1]["steps_per_s"],
                   "heldout_actions": {"untrained": actions(before2), "trained": actions(after2),
                                       "zero_action": actions(after2, "eval/zero_action")}},
        "policy": {"dir": str(policy_dir), "eval_command": shlex.join(["psr", *eval_argv])},
        "closed_loop": closed_loop_summary(c, closed, closed_knockout),
        "stages": stages,
        "total_wall_s": time.perf_counter() - wall0,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    log("\n" + format_table(summary))
    log(f"\nwrote {out / 'summary.json'}")
    log(f"closed loop again from the saved policy: {summary['policy']['eval_command']}")
    return summary


def knockout_argv(eval_argv: list[str]) -> list[str]:
    """The closed loop's command line with every touch stream knocked out (`--knockout effort,ft`)."""
    return [*eval_argv, "--knockout", ",".join(TOUCH)]


def _counts(result: Mapping[str, Any]) -> dict[str, int]:
    trials = result["trials"]
    return {"successes": sum(bool(t["success"]) for t in trials), "episodes": len(trials)}


def closed_loop_summary(c: DemoConfig, closed: Mapping[str, Any],
                        knockout: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """summary.json's `closed_loop`: how it ran, `successes` of `episodes`, and `psr sim eval`'s whole result;
    with `knockout` (the same episodes without touch) also `knockout_touch`: its streams, successes, episodes
    and whole result."""
    summary = {"replan_interval": c.replan_interval, "ensemble_decay": c.ensemble_decay, "eval_seed": c.eval_seed,
               **_counts(closed), "psr_vla": dict(closed)}
    if knockout is not None:
        summary["knockout_touch"] = {"knockout": list(knockout["knockout"]), **_counts(knockout),
                                     "psr_vla": dict(knockout)}
    return summary


def format_table(s: Mapping[str, Any]) -> str:
    """The held-out results and per-step wall times."""
    lines = ["held-out (normalized space)", f"  {'Stage 1 target':<16}{'untrained':>11}{'trained':>11}"
             f"{'persistence':>13}{'trained/pers.':>15}"]
    for k, v in s["stage1"]["heldout"].items():
        lines.append(f"  {k:<16}{v['untrained_mse']:>11.4f}{v['mse']:>11.4f}{v['persistence_mse']:>13.4f}"
                     f"{v['ratio']:>15.3f}")
    a = s["stage2"]["heldout_actions"]
    lines.append(f"  {'Stage 2 actions':<34}{'MSE':>9}{'L1':>9}")
    for label, key in (("untrained (= pi0.5 alone)", "untrained"), ("trained", "trained"),
                       ("zero action", "zero_action")):
        lines.append(f"  {label:<34}{a[key]['mse']:>9.4f}{a[key]['l1']:>9.4f}")
    cl = s["closed_loop"]
    ensemble = "" if cl["ensemble_decay"] is None else f", ensemble m={cl['ensemble_decay']:g}"
    lines.append(f"  closed loop: {cl['successes']}/{cl['episodes']} episodes succeeded, 95% Wilson "
                 f"[{cl['psr_vla']['wilson95'][0]:.2f}, {cl['psr_vla']['wilson95'][1]:.2f}] (replan every "
                 f"{cl['replan_interval']} steps{ensemble})")
    if "knockout_touch" in cl:
        ko = cl["knockout_touch"]
        lo, hi = ko["psr_vla"]["wilson95"]
        lines.append(f"  without touch (--knockout {','.join(ko['knockout'])}): {ko['successes']}/{ko['episodes']} "
                     f"episodes succeeded, 95% Wilson [{lo:.2f}, {hi:.2f}]")
    lines.append(f"  Stage 1 loss {s['stage1']['first_loss']:.3f} -> {s['stage1']['final_loss']:.3f} "
                 f"({s['stage1']['steps']} steps); Stage 2 loss {s['stage2']['first_loss']:.3f} -> "
                 f"{s['stage2']['final_loss']:.3f} ({s['stage2']['steps']} steps)")
    lines.append(f"  {'step':<14}{'wall s':>8}{'load':>12}")
    for name, st in s["stages"].items():
        lines.append(f"  {name:<14}{st['wall_s']:>8.1f}{st['load_avg_1m'][0]:>6.1f}/{st['load_avg_1m'][1]:<5.1f}")
    lines.append(f"  {'total':<14}{s['total_wall_s']:>8.1f}")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------------------
# CLI


def default_compile_cache() -> str:
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "psr-jax", "xla")


_FLAGS: tuple[tuple[str, str, Any], ...] = (
    ("--steps-stage1", "steps_stage1", positive_int),
    ("--steps-stage2", "steps_stage2", positive_int),
    ("--episodes", "episodes", positive_int),
    ("--data-seed", "data_seed", nonnegative_int),
    ("--image-size", "image_size", positive_int),
    ("--eval-episodes", "eval_episodes", positive_int),
    ("--replan-interval", "replan_interval", positive_int),
    ("--ensemble-decay", "ensemble_decay", nonnegative_float),
)


def _run(args: argparse.Namespace) -> int:
    overrides = {field: getattr(args, field) for _, field, _ in _FLAGS if getattr(args, field) is not None}
    try:
        config = demo_preset(args.preset, **overrides)
    except ValueError as e:
        sys.stderr.write(f"psr demo: {e}\n")
        return 2
    if args.set1:
        config = config.replace(set_stage1=(*config.set_stage1, *args.set1))
    if args.set2:
        config = config.replace(set_stage2=(*config.set_stage2, *args.set2))
    if not args.no_compile_cache:
        import jax

        cache = args.compile_cache or default_compile_cache()
        pathlib.Path(cache).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
        print(f"XLA compilation cache: {cache}", flush=True)
    try:
        run_demo(config, args.out, fixture=args.fixture, log=lambda s: print(s, flush=True))
    except (FileNotFoundError, RuntimeError) as e:
        if args.debug:
            raise
        sys.stderr.write(f"psr demo: {e}\n")
        return 2
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("demo", help="the main job: generate -> train stage1 -> train stage2 -> evaluate -> "
                                           "closed loop, on the sim preset", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--preset", default="sim", help=f"demo size: {', '.join(PRESETS)} (default sim)")
    for flag, field, typ in _FLAGS:
        p.add_argument(flag, dest=field, type=typ, default=None,
                       help=f"default: the preset's {field} ({getattr(DemoConfig(), field)} in sim)")
    p.add_argument("--set1", action="append", default=[], metavar="KEY=VALUE", help="extra --set of Stage 1")
    p.add_argument("--set2", action="append", default=[], metavar="KEY=VALUE", help="extra --set of Stage 2")
    p.add_argument("--fixture", default=str(DEFAULT_FIXTURE),
                   help="openpi pi0.5 checkpoint directory (holds params/) of the sim_tiny presets")
    p.add_argument("--compile-cache", default=None, help="persistent XLA compilation cache directory "
                   "(default $JAX_COMPILATION_CACHE_DIR or ~/.cache/psr-jax/xla)")
    p.add_argument("--no-compile-cache", action="store_true", help="compile everything afresh")
    p.add_argument("--debug", action="store_true")
    p.set_defaults(func=_run)


if __name__ == "__main__":  # python -m psr_eval.programs.demo [flags] == psr demo [flags]
    from psr_eval.programs.cli import main

    sys.exit(main(["demo", *sys.argv[1:]]))
