"""`psr reproduce`: the paper's comparisons on the sim suite, from data to tables, with one command.

    psr reproduce --budget smoke|cpu|paper --tasks T1,T2,... --out DIR [--pi05 PARAMS_DIR] [--tokenizer MODEL]

For every task, in this order (each step is the `psr` command itself, run in this process):

  data            psr sim generate                      train / held-out split by whole episodes
  stage1          psr train stage1                      one Stage 1 per task (PSR-VLA and its ablations)
  stage1_eval     psr eval stage1                       Stage-1 MSE vs persistence (the Stage-1 table)
  <run>           psr train stage2 --method M           the same Stage-2 budget for every run (RUNS below)
  <run>/actions   psr eval actions                      action MSE / L1 over complete held-out episodes
  <run>/closed    psr sim eval --policy <run>/policy    `trials` episodes per method on one fixed seed schedule
  reference/*     psr sim eval --policy scripted|blind|hold  what the task allows (privileged expert), the
                                                        expert without touch, and a policy that never moves
  reference/scripted_noise_<s>mrad                      the expert with known arm-joint target errors
                  psr sim eval --action-noise           (the error budget, Budget.action_noise_mrad)

then DIR/results.json, DIR/report.md (Table I: closed-loop successes with 95% Wilson intervals; Table II: the
ablations' action MSE / L1; the Stage-1 table; the error budget next to every learned run's held-out
arm-joint RMSE in radians) and PNG bar charts.

Resume. Each finished step leaves DIR/<task>/steps/<step>.json (its command, wall time, load); a rerun
skips every step whose record holds the same command, so an interrupted reproduction continues where it
stopped (a half-trained run resumes from its own checkpoints: `psr train` without `--fresh`). DIR/reproduce.json
pins the budget: a rerun with another budget is an error, more tasks are fine.

The closed-loop seed schedule is fixed before any evaluation: episode i of every method on a task uses
seed `eval_seed + i` (far from the demonstrations' seeds), and every trial counts.

No einsums here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import shlex
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from psr_train.run_files import POLICY, RESULT

from openpi_bridge.errors import ConfigError, ExpectedError, lookup

REPORT = "report.md"
RESULTS = "results.json"
PINNED = "reproduce.json"
FORMAT_VERSION = 1


class ReproduceError(ExpectedError, RuntimeError):
    """A step of the reproduction failed, or DIR belongs to another budget: one line, exit 2."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """Sizes of one reproduction; every method and ablation of a task gets the same Stage-2 budget."""

    name: str
    preset: str  # psr train preset (sim_tiny: the embedded test pi0.5; paper: pi05_base, needs --pi05)
    episodes: int  # expert demonstrations per task (train + held out)
    heldout_fraction: float
    image_size: int  # camera pixels of the sim (data and closed loop)
    steps_stage1: int
    steps_stage2: int  # every Stage-2 run of a hard or medium task (the task's `difficulty`)
    set_stage1: tuple[str, ...] = ()  # --set of Stage 1 (on top of the preset)
    set_stage2: tuple[str, ...] = ()  # --set of every Stage-2 run (on top of the preset and the run's own)
    trials: int = 20  # closed-loop episodes per method and task (paper protocol: 20)
    replan_interval: int = 10  # actions executed per chunk in the closed loop
    max_sim_steps: int | None = None  # closed-loop step limit (None: the task's own)
    eval_stride: int = 1  # offline action error: a window at every stride-th step of each held-out episode
    data_seed: int = 0
    eval_seed: int = 10_000  # closed-loop episode i uses eval_seed + i, far from the demonstrations' seeds
    # The tasks' error budget: the scripted expert on the same seeds with an N(0, sigma^2) offset on every
    # arm-joint target, one draw per replan interval (`psr sim eval --action-noise`), for each sigma in
    # milliradians; set next to every learned run's held-out arm-joint RMSE (`psr eval actions`, raw units).
    action_noise_mrad: tuple[float, ...] = ()
    # Stage-2 steps of an easy task (None: steps_stage2). The paper: 30k updates on hard and medium tasks,
    # 10k on easy ones (Sec. IV, Implementation Details).
    steps_stage2_easy: int | None = None
    # optimizer.decay_steps of every run: None ends each run's cosine at its own last step (the small
    # budgets); a number fixes one schedule whatever a run's length (paper: 5k warmup + a 50k cosine, 55k in
    # openpi's convention, OptimizerConfig), so a 10k-step run stops early on it, as in the paper.
    decay_steps: int | None = None
    # DART (`psr sim generate --inject-noise`): the expert's demonstrations executed with N(0, sigma^2) on its
    # arm channels (radians; one draw per 10 steps) while the clean actions are recorded. None: clean data.
    inject_noise: float | None = None
    # False: only Table I's four methods are trained (the PSR-VLA ablations of Table II are skipped, and the
    # report says so): the cpu budget spends their four Stage-2 runs per task on longer method runs.
    ablations: bool = True

    def __post_init__(self) -> None:
        for f in ("episodes", "image_size", "steps_stage1", "steps_stage2", "trials", "replan_interval", "eval_stride"):
            if getattr(self, f) < 1:
                raise ConfigError(f"budget {self.name}: {f} must be >= 1, got {getattr(self, f)}")
        for f in ("steps_stage2_easy", "decay_steps"):
            if getattr(self, f) is not None and getattr(self, f) < 2:
                raise ConfigError(f"budget {self.name}: {f} must be >= 2 or None, got {getattr(self, f)}")
        if self.inject_noise is not None and not (math.isfinite(self.inject_noise) and self.inject_noise > 0):
            raise ConfigError(f"budget {self.name}: inject_noise must be finite and > 0 or None, got {self.inject_noise}")
        if any(not (math.isfinite(x) and x > 0) for x in self.action_noise_mrad):
            raise ConfigError(f"budget {self.name}: action_noise_mrad must be finite and > 0, got {self.action_noise_mrad}")

    def stage2_steps(self, difficulty: str) -> int:
        """Stage-2 steps of a task of this difficulty (`psr_eval.sim.tasks.base.DIFFICULTIES`)."""
        if difficulty == "easy" and self.steps_stage2_easy is not None:
            return self.steps_stage2_easy
        return self.steps_stage2

    def runs(self) -> tuple[RunSpec, ...]:
        """The Stage-2 runs of this budget: every RUNS entry, or Table I's methods alone without ablations."""
        return RUNS if self.ablations else tuple(r for r in RUNS if r.closed_loop)

    def seeds(self) -> list[int]:
        return [self.eval_seed + i for i in range(self.trials)]

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))


# psr eval stage1 / psr eval actions measure every run afterwards; the programs' own held-out passes would
# only repeat them (and cost a compile per run).
_NO_TRAIN_EVAL = ("data.eval_batches=0",)


def _paper_horizons() -> tuple[str, ...]:
    """The paper's p = k = 30 (1.0 s at 30 Hz, the `sim` preset's `SIM_HORIZON`) as --set items, written into
    the cpu budget's commands although the preset has them too: a reproduction made at the preset's earlier
    10 then reads as another budget (an error naming the difference), not as one to resume at 30."""
    from psr_train.config import SIM_HORIZON

    return (f"psr.horizon={SIM_HORIZON}", f"pi05.action_horizon={SIM_HORIZON}")


def _cpu() -> Budget:
    """Table I on two tasks within 3 hours on 2 CPU cores, one `psr reproduce` process per task: the `sim`
    preset (a CPU-sized pi0.5 at the cameras' native 64 px, 16 tokens each; all runs of a task start from
    the same pi0.5 drawn from its seed), 120 DART demonstrations per task (5 mrad, 96 train / 24 held out),
    Stage 1 1000 steps, every method's Stage 2 1000 steps at batch 32 with the preset's rates (3e-4 peak,
    cosine to 3e-5; README "The sim recipe" has the sweep they were chosen on: held-out action error stops
    improving after ~500 steps of 32 windows on 96 demonstrations), 40 closed-loop episodes per method and
    task, replanning every 5 actions, at the paper's horizons p = k = 30 (1.0 s; `_paper_horizons`). The
    PSR-VLA ablations (Table II) are not run at this budget (4 more Stage-2 runs per task).
    Written out, not read from `psr demo`'s defaults, so that a finished reproduction stays valid when the
    demo is retuned.

    History: the `sim_tiny` preset (cameras upsampled to 224 px, 3.4 s a step) at 24 clean demonstrations,
    120 steps at 1e-2 and batch 4 (the second cpu reproduction), and at 1e-3 for 40 steps (the first): every
    learned run's held-out action MSE was worse than the zero action's and every learned closed-loop episode
    failed."""
    return Budget(name="cpu", preset="sim", episodes=120, heldout_fraction=0.2, image_size=64, steps_stage1=1000,
                  steps_stage2=1000, set_stage1=(*_NO_TRAIN_EVAL, *_paper_horizons()),
                  set_stage2=(*_NO_TRAIN_EVAL, *_paper_horizons()), trials=40,
                  replan_interval=5, eval_stride=20, action_noise_mrad=(2.0, 5.0, 10.0, 20.0), inject_noise=0.005,
                  ablations=False)


def _smoke() -> Budget:
    """Every path with a few steps (CI): tiny data, 2-3 training steps, 2 short closed-loop episodes."""
    quick = ("data.prefetch=0", "optimizer.warmup_steps=1", "data.eval_batches=0")
    return Budget(name="smoke", preset="sim_tiny", episodes=4, heldout_fraction=0.25, image_size=32, steps_stage1=3,
                  steps_stage2=2, set_stage1=quick, set_stage2=(*quick, "eval_flow_steps=2"), trials=2,
                  replan_interval=10, max_sim_steps=10, eval_stride=25, action_noise_mrad=(5.0,))


def _paper() -> Budget:
    """The paper's recipe (Sec. IV, Implementation Details) for a GPU cluster; needs --pi05 and --tokenizer:
    batch 32, AdamW, 5k warmup to 2e-5 and a cosine to 2e-6 over the next 50k steps for every run whatever
    its length; Stage 1 10k steps; Stage 2 30k steps on hard and medium tasks, 10k on easy ones (each sim
    task's `difficulty` says which group of the paper's tasks it stands in for). The rates are written out
    (not read from the preset) so the planned commands state them."""
    rates = ("optimizer.peak_lr=2e-05", "optimizer.decay_lr=2e-06", "optimizer.warmup_steps=5000")
    return Budget(name="paper", preset="paper", episodes=200, heldout_fraction=0.1, image_size=224, steps_stage1=10_000,
                  steps_stage2=30_000, steps_stage2_easy=10_000, decay_steps=55_000, set_stage1=rates,
                  set_stage2=rates, trials=20, replan_interval=10, eval_stride=1,
                  action_noise_mrad=(2.0, 5.0, 10.0, 20.0))


BUDGETS: Mapping[str, Callable[[], Budget]] = {"smoke": _smoke, "cpu": _cpu, "paper": _paper}


def get_budget(name: str) -> Budget:
    return lookup(BUDGETS, name, "budget")()


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One Stage-2 run: a method, and for PSR-VLA an ablation (paper Q1-Q3)."""

    name: str  # directory and results.json key
    method: str  # pi05 | forcevla | forcevla2 | psr_vla
    ablation: str | None = None  # no_stage1 | shared_z6 | reversed | output_level
    stage1_init: bool = False  # --init the task's Stage-1 run (else --init none)
    sets: tuple[str, ...] = ()
    closed_loop: bool = True  # Table I row (the ablations are compared offline, Table II)


RUNS: tuple[RunSpec, ...] = (
    RunSpec("pi05", "pi05"),
    RunSpec("forcevla", "forcevla"),
    RunSpec("forcevla2", "forcevla2"),
    RunSpec("psr_vla", "psr_vla", stage1_init=True),
    RunSpec("no_stage1", "psr_vla", ablation="no_stage1", closed_loop=False),  # Q1: w/o Stage-1 pretraining
    RunSpec("shared_z6", "psr_vla", ablation="shared_z6", stage1_init=True, sets=("injection.alignment=shared_z6",),
            closed_loop=False),  # Q2
    RunSpec("reversed", "psr_vla", ablation="reversed", stage1_init=True, sets=("injection.alignment=reversed",),
            closed_loop=False),  # Q2
    RunSpec("output_level", "psr_vla", ablation="output_level", stage1_init=True,
            sets=("injection.alignment=output_level",), closed_loop=False),  # Q3
)
METHOD_ROWS: tuple[str, ...] = tuple(r.name for r in RUNS if r.closed_loop)  # Table I: the four methods
ABLATION_ROWS: tuple[str, ...] = ("psr_vla", "no_stage1", "shared_z6", "reversed", "output_level")  # Table II
REFERENCES: tuple[str, ...] = ("scripted", "blind", "hold")  # privileged expert, no force feedback, no motion


# -------------------------------------------------------------------------------------------------
# Steps and their records


@dataclasses.dataclass(frozen=True)
class Step:
    task: str
    name: str  # e.g. "data", "stage1", "psr_vla/train", "psr_vla/actions", "reference/scripted"
    argv: tuple[str, ...]  # the psr command, without "psr"

    @property
    def command(self) -> str:
        return shlex.join(["psr", *self.argv])


def _record_path(out: pathlib.Path, step: Step) -> pathlib.Path:
    return out / step.task / "steps" / (step.name.replace("/", "__") + ".json")


def _load() -> float:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return math.nan


def plan(budget: Budget, tasks: Sequence[str], out: pathlib.Path, pi05: str | None, *,
         tokenizer: str | None = None) -> list[Step]:
    """Every step of the reproduction, in execution order (commands only; nothing runs). `tokenizer`
    (`--tokenizer`, PaliGemma's SentencePiece model) reaches every training run as data.tokenizer."""
    from psr_eval.sim.tasks import get_task

    b = budget
    pi05_flag = ["--pi05", pi05] if pi05 else []
    tok_set = (f"data.tokenizer={tokenizer}",) if tokenizer else ()
    steps: list[Step] = []
    for task in tasks:
        root = out / task
        data = str(root / "data")
        dart = ("--inject-noise", f"{b.inject_noise:g}") if b.inject_noise is not None else ()
        steps.append(Step(task, "data", ("sim", "generate", "--task", task, "--episodes", str(b.episodes), "--out", data,
                                         "--seed", str(b.data_seed), "--image-size", str(b.image_size),
                                         "--heldout-fraction", str(b.heldout_fraction), *dart, "--overwrite")))

        s1 = root / "stage1"
        steps.append(Step(task, "stage1", _train(b, data, pi05_flag, "stage1", s1, b.steps_stage1, (*b.set_stage1, *tok_set), ())))
        steps.append(Step(task, "stage1_eval", ("eval", "stage1", "--run", str(s1), "--data", data,
                                                "--out", str(root / "stage1_eval"))))
        for r in b.runs():
            run_dir = root / r.name
            extra = ["--method", r.method, "--init", str(s1) if r.stage1_init else "none"]
            steps.append(Step(task, f"{r.name}/train", _train(b, data, pi05_flag, "stage2", run_dir,
                                                              b.stage2_steps(get_task(task).difficulty),
                                                              (*b.set_stage2, *tok_set, *r.sets), extra)))
            steps.append(Step(task, f"{r.name}/actions", (
                "eval", "actions", "--policy", str(run_dir / POLICY), "--data", data, "--stride", str(b.eval_stride),
                "--seed", "0", "--out", str(run_dir / "actions.json"))))
            if r.closed_loop:
                steps.append(Step(task, f"{r.name}/closed_loop", _sim_eval(b, task, str(run_dir / POLICY),
                                                                           run_dir / "closed_loop.json")))
        for ref in REFERENCES:
            steps.append(Step(task, f"reference/{ref}", _sim_eval(b, task, ref, root / "reference" / f"{ref}.json")))
        for sigma in b.action_noise_mrad:
            name = noise_reference(sigma)
            steps.append(Step(task, f"reference/{name}", (*_sim_eval(b, task, "scripted", root / "reference" / f"{name}.json"),
                                                           "--action-noise", f"{sigma / 1e3:g}")))
    return steps


def noise_reference(sigma_mrad: float) -> str:
    """The error-budget reference's name, e.g. scripted_noise_5mrad."""
    return f"scripted_noise_{sigma_mrad:g}mrad"


def _train(b: Budget, data: str, pi05_flag: Sequence[str], stage: str, run_dir: pathlib.Path, steps: int,
           sets: Sequence[str], extra: Sequence[str]) -> tuple[str, ...]:
    """`psr train STAGE ...`: no --fresh, so an interrupted run resumes from its own checkpoints."""
    argv = ["train", stage, "--preset", b.preset, "--data", data, *pi05_flag, "--out", str(run_dir),
            "--steps", str(steps), "--eval-every", "0", "--save-every", str(max(steps // 4, 1)), *extra,
            "--set", f"optimizer.decay_steps={b.decay_steps or max(steps, 2)}"]
    for s in sets:
        argv += ["--set", s]
    return tuple(argv)


def _sim_eval(b: Budget, task: str, policy: str, out: pathlib.Path) -> tuple[str, ...]:
    argv = ["sim", "eval", "--task", task, "--policy", policy, "--episodes", str(b.trials), "--seed", str(b.eval_seed),
            "--replan-interval", str(b.replan_interval), "--image-size", str(b.image_size), "--out", str(out)]
    if b.max_sim_steps is not None:
        argv += ["--max-steps", str(b.max_sim_steps)]
    return tuple(argv)


def _pin(out: pathlib.Path, budget: Budget, pi05: str | None) -> None:
    """DIR/reproduce.json: the budget a directory belongs to (checked on every rerun)."""
    pinned = out / PINNED
    want = {"format_version": FORMAT_VERSION, "budget": budget.to_json(), "pi05": pi05}
    if pinned.exists():
        try:
            have = json.loads(pinned.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ReproduceError(f"{pinned}: unreadable ({e}); use another --out") from None
        if isinstance(have, dict) and isinstance(have.get("budget"), dict):  # fields added since: their defaults
            have["budget"] = {**_added_budget_fields(), **have["budget"]}
        if have != want:
            old = have.get("budget", {}) if isinstance(have, dict) else {}
            diff = sorted(k for k in set(old) | set(want["budget"]) if old.get(k) != want["budget"].get(k))
            if isinstance(have, dict) and have.get("pi05") != pi05:
                diff.append("pi05")
            raise ReproduceError(f"--out {out} holds a reproduction with another budget (differs in {diff}); "
                                 f"use another --out, or the same --budget")
        return
    if out.exists() and any(out.iterdir()):
        raise ReproduceError(f"--out {out} exists and is not a reproduction directory; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    pinned.write_text(json.dumps(want, indent=1) + "\n")


def _added_budget_fields() -> dict[str, Any]:
    """Budget fields that a reproduce.json written before they existed lacks, at their defaults."""
    added = ("steps_stage2_easy", "decay_steps", "inject_noise", "ablations")
    return {f.name: f.default for f in dataclasses.fields(Budget) if f.name in added}


def run_steps(steps: Sequence[Step], out: pathlib.Path, *, psr: Callable[[list[str]], int] | None = None,
              log: Callable[[str], None] = print) -> dict[str, int]:
    """Runs every step whose record is missing or names another command; returns {"ran": n, "skipped": m}."""
    if psr is None:
        from psr_eval.programs.cli import main as psr
    ran = skipped = 0
    for i, step in enumerate(steps, 1):
        record = _record_path(out, step)
        head = f"[{i}/{len(steps)}] {step.task} {step.name}"
        if record.exists():
            try:
                done = json.loads(record.read_text())
            except (OSError, json.JSONDecodeError):
                done = {}
            if done.get("argv") == list(step.argv):
                log(f"{head}: done before ({done.get('wall_s', float('nan')):.0f} s), skipped")
                skipped += 1
                continue
        log(f"{head}: {step.command}   (load average {_load():.2f})")
        t0, load0 = time.perf_counter(), _load()
        rc = psr(list(step.argv))
        if rc != 0:
            raise ReproduceError(f"step {step.task} {step.name} failed (exit {rc}): {step.command}; fix it and rerun "
                                 f"the same psr reproduce command to continue")
        wall = time.perf_counter() - t0
        record.parent.mkdir(parents=True, exist_ok=True)
        tmp = record.with_suffix(".tmp")
        tmp.write_text(json.dumps({"argv": list(step.argv), "command": step.command, "wall_s": wall,
                                   "load_avg_1m": [load0, _load()], "finished": time.time()}, indent=1) + "\n")
        os.replace(tmp, record)  # atomic: a record exists only for a finished step
        log(f"    -> {wall:.1f} s")
        ran += 1
    return {"ran": ran, "skipped": skipped}


# -------------------------------------------------------------------------------------------------
# Results


def _read(path: pathlib.Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ReproduceError(f"{path} is missing: rerun psr reproduce to finish the reproduction") from None


def collect(budget: Budget, tasks: Sequence[str], out: pathlib.Path, steps: Sequence[Step]) -> dict[str, Any]:
    """results.json from the finished steps' outputs."""
    from psr_eval.offline import success_table

    runs: dict[str, dict[str, Any]] = {}
    stage1: dict[str, Any] = {}
    references: dict[str, dict[str, Any]] = {}
    counts: dict[str, dict[str, tuple[int, int]]] = {m: {} for m in METHOD_ROWS}
    ref_counts: dict[str, dict[str, tuple[int, int]]] = {r: {} for r in REFERENCES}
    noise_counts: dict[str, dict[str, tuple[int, int]]] = {f"{x:g} mrad": {} for x in budget.action_noise_mrad}
    for task in tasks:
        root = out / task
        stage1[task] = _read(root / "stage1_eval" / "stage1.json")["targets"]
        runs[task] = {}
        for r in budget.runs():
            run_dir = root / r.name
            result = _read(run_dir / RESULT)
            actions = _read(run_dir / "actions.json")
            entry: dict[str, Any] = {
                "method": r.method, "ablation": r.ablation, "run_dir": str(run_dir), "init": "stage1" if r.stage1_init else "none",
                "sets": list(r.sets), "num_params": result.get("num_params"), "steps": result.get("steps"),
                "train_wall_s": result.get("wall_s"), "final_loss": (result.get("final") or {}).get("loss"),
                "actions": {k: actions[k] for k in ("mse", "l1", "count", "episodes", "windows", "stride", "seed")
                            if k in actions},
                "zero_action": actions.get("zero_action"),
                "arm_rmse_rad": _arm_rmse(actions),
            }
            if r.closed_loop:
                closed = _read(run_dir / "closed_loop.json")
                wins = sum(bool(t["success"]) for t in closed["trials"])
                counts[r.name][task] = (wins, len(closed["trials"]))
                entry["closed_loop"] = {"successes": wins, "trials": len(closed["trials"]),
                                        "success_rate": closed["success_rate"], "wilson95": closed["wilson95"],
                                        "seeds": [t["seed"] for t in closed["trials"]],
                                        "failures": _failure_counts(closed["trials"])}
            runs[task][r.name] = entry
        references[task] = {}
        for ref in REFERENCES:
            closed = _read(root / "reference" / f"{ref}.json")
            wins = sum(bool(t["success"]) for t in closed["trials"])
            ref_counts[ref][task] = (wins, len(closed["trials"]))
            references[task][ref] = {"successes": wins, "trials": len(closed["trials"]),
                                     "failures": _failure_counts(closed["trials"])}
        for sigma in budget.action_noise_mrad:
            closed = _read(root / "reference" / f"{noise_reference(sigma)}.json")
            noise_counts[f"{sigma:g} mrad"][task] = (sum(bool(t["success"]) for t in closed["trials"]), len(closed["trials"]))
    table_i = success_table(counts)
    table_ii = {a: {t: {"mse": runs[t][a]["actions"]["mse"], "l1": runs[t][a]["actions"]["l1"]} for t in tasks}
                for a in ABLATION_ROWS} if budget.ablations else {}
    walls, spans = {}, []
    for step in steps:
        rec = _record_path(out, step)
        if rec.exists():
            done = json.loads(rec.read_text())
            walls[f"{step.task} {step.name}"] = done.get("wall_s")
            if done.get("finished") is not None and done.get("wall_s") is not None:
                spans.append((done["finished"] - done["wall_s"], done["finished"]))
    return {
        "format_version": FORMAT_VERSION,
        "budget": budget.to_json(),
        "tasks": list(tasks),
        "seed_schedule": {t: budget.seeds() for t in tasks},
        "methods": list(METHOD_ROWS),
        "ablations": [r.ablation or "full" for r in budget.runs() if r.name in ABLATION_ROWS] if budget.ablations else [],
        "runs": runs,
        "table_i": table_i,
        "references": {"table": success_table(ref_counts), "by_task": references},
        "table_ii": table_ii,
        "error_budget": {"sigma_mrad": list(budget.action_noise_mrad), "table": success_table(noise_counts)
                         if noise_counts else {}},
        "stage1": stage1,
        "spread": spread(table_i, tasks),
        "step_wall_s": walls,
        "total_step_wall_s": float(sum(w for w in walls.values() if w is not None)),
        # First step's start to last step's end (less than the sum when steps ran in parallel processes,
        # more when a rerun resumed later).
        "wall_clock_span_s": float(max(e for _, e in spans) - min(b for b, _ in spans)) if spans else None,
    }


def _arm_rmse(actions: Mapping[str, Any]) -> float | None:
    """The held-out RMS error over the sim's arm-joint channels, radians (None when the file has no `raw`)."""
    from psr_eval.sim.action_noise import ARM_CHANNELS

    rmse = (actions.get("raw") or {}).get("rmse")
    if not rmse or len(rmse) <= max(ARM_CHANNELS):
        return None
    return float(math.sqrt(sum(rmse[c] ** 2 for c in ARM_CHANNELS) / len(ARM_CHANNELS)))


def _failure_counts(trials: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """{"timeout": n, "force limit": m, "sustained force limit": k, ...}: why the failed episodes failed (the
    task's reason, numbers dropped)."""
    out: dict[str, int] = {}
    for t in trials:
        if t["success"]:
            continue
        reason = str(t.get("failure") or "unknown")
        key = reason.split(" ")[0] if reason != "timeout" else "timeout"
        key = {"peak": "force limit", "sustained": "sustained force limit"}.get(key, key)
        out[key] = out.get(key, 0) + 1
    return out


def spread(table_i: Mapping[str, Mapping[str, Any]], tasks: Sequence[str]) -> dict[str, Any]:
    """Whether the closed loop can separate methods at all: per task, all methods at 0 (floor), all at the
    maximum (saturated), or spread; and which method pairs have non-overlapping intervals overall."""
    from psr_eval.offline import intervals_overlap

    per_task = {}
    for t in tasks:
        rates = [table_i[m][t]["success_rate"] for m in table_i]
        per_task[t] = "all fail" if max(rates) == 0 else "all succeed" if min(rates) == 1 else "spread"
    pairs = []
    names = list(table_i)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            pairs.append({"a": a, "b": b, "separated": not intervals_overlap(table_i[a]["overall"], table_i[b]["overall"])})
    return {"per_task": per_task, "pairs": pairs, "any_separated": any(p["separated"] for p in pairs)}


def write_report(results: Mapping[str, Any], out: pathlib.Path) -> list[pathlib.Path]:
    """DIR/report.md and the PNGs; returns the PNG paths."""
    from psr_eval import plots, report

    figs = [plots.plot_success_rates(out / "success_rates.png", results["table_i"],
                                     title=f"closed loop, {results['budget']['trials']} trials per cell (budget "
                                           f"{results['budget']['name']})")]
    if results["table_ii"]:
        figs.append(plots.plot_ablations(out / "ablations.png", results["table_ii"],
                                         title="held-out action error (normalized), PSR-VLA ablations"))
    table_ii = (report.table_ii(results["table_ii"]) if results["table_ii"] else
                "Not run at this budget (`Budget.ablations` is off: its Stage-2 time goes to the four methods).")
    b = results["budget"]
    lines = [f"# Reproduction on the sim suite (budget `{b['name']}`)", "",
             f"Tasks: {', '.join(results['tasks'])}. Training preset `{b['preset']}`; {b['episodes']} demonstrations "
             f"per task ({b['heldout_fraction']:.0%} held out by episode); Stage 1 {b['steps_stage1']} steps, every "
             f"Stage-2 run {b['steps_stage2']} steps"
             + (f" ({b['steps_stage2_easy']} on easy tasks)" if b.get("steps_stage2_easy") else "")
             + f". Closed loop: {b['trials']} episodes per method and task on seeds "
             f"{b['eval_seed']}..{b['eval_seed'] + b['trials'] - 1} (fixed before evaluation, every trial counted), "
             f"replanning every {b['replan_interval']} actions. Wall clock from the first step's start to the last "
             f"step's end: {_minutes(results.get('wall_clock_span_s'))}; sum of the steps' wall times "
             f"{results['total_step_wall_s'] / 60:.1f} min (steps of several `psr reproduce` processes may overlap).",
             "",
             "## Table I: closed-loop success (95% Wilson intervals)", "", report.table_i(results["table_i"]), "",
             "Reference policies on the same seeds (not learned: the scripted expert with privileged perception, "
             "the same expert without force feedback, and `hold`, which commands its start pose all episode):", "",
             report.table_i(results["references"]["table"]), "",
             *(f"- {line}" for line in report.separations(results["references"]["table"])), "",
             "Which comparisons separate (overall, non-overlapping Wilson intervals):", "",
             *(f"- {line}" for line in report.separations(results["table_i"])), "",
             _spread_text(results), "",
             *_error_budget_text(results),
             "## Table II: PSR-VLA ablations, held-out action error (normalized action space, action-mask dims)", "",
             table_ii, "",
             "All runs (every method), held-out action MSE / L1 next to the zero action:", "",
             _all_runs_table(results), "",
             "## Stage 1: held-out forecasting error vs persistence", "", report.stage1_table(results["stage1"]), "",
             "## Figures", "", *(f"![{p.stem}]({p.name})" for p in figs), ""]
    (out / REPORT).write_text("\n".join(lines))
    return figs


def _minutes(seconds: float | None) -> str:
    return "unknown" if seconds is None else f"{seconds / 60:.1f} min"


def _spread_text(results: Mapping[str, Any]) -> str:
    s = results["spread"]
    parts = [f"{t}: {v}" for t, v in s["per_task"].items()]
    text = "Spread: " + "; ".join(parts) + "."
    if not s["any_separated"]:
        text += (" No pair of methods separates at this budget: the comparison cannot rank the methods here "
                 "(a comparison is only as good as its spread).")
    if all(v == "all fail" for v in s["per_task"].values()):
        text += (" Every learned method fails every episode while the reference policies above show what the "
                 "tasks allow on the same seeds; the error budget below says how far the learned policies' "
                 "targets are from what the tasks tolerate.")
    return text


def _error_budget_text(results: Mapping[str, Any]) -> list[str]:
    """The error-budget section: the expert under known arm-joint target errors next to the learned runs'."""
    from psr_eval import report

    eb = results.get("error_budget") or {}
    if not eb.get("table"):
        return []
    rmse = {f"{t} {m}": results["runs"][t][m].get("arm_rmse_rad") for t in results["tasks"] for m in results["methods"]}
    known = [f"{k} {v * 1e3:.0f} mrad" for k, v in rmse.items() if v is not None]
    return ["## Error budget: how much action error the tasks tolerate", "",
            "The scripted expert on the same seeds with an N(0, sigma^2) offset on every arm-joint target, one draw "
            f"per {results['budget']['replan_interval']} steps (what a chunked policy's error looks like; "
            "`psr sim eval --action-noise`):", "",
            report.table_i(eb["table"]), "",
            "Held-out arm-joint RMSE of each learned method's targets, in the same units (`psr eval actions`, "
            "`raw.rmse`): " + ("; ".join(known) if known else "not recorded") + ".", ""]


def _all_runs_table(results: Mapping[str, Any]) -> str:
    from psr_eval.report import _table

    rows = []
    for task, runs in results["runs"].items():
        for name, r in runs.items():
            z = r.get("zero_action") or {}
            params = (r.get("num_params") or {}).get("total")
            arm = r.get("arm_rmse_rad")
            rows.append([task, name, r["method"], r["ablation"] or "-", f"{r['actions']['mse']:.4f}",
                         f"{r['actions']['l1']:.4f}", f"{z.get('mse', math.nan):.4f}",
                         f"{arm * 1e3:.1f}" if arm is not None else "-",
                         f"{params:,}" if isinstance(params, int) else "-"])
    return _table(["task", "run", "method", "ablation", "MSE", "L1", "zero-action MSE", "arm RMSE (mrad)",
                   "parameters"], rows)


def reproduce(budget: Budget, tasks: Sequence[str], out: str | os.PathLike, *, pi05: str | None = None,
              tokenizer: str | None = None, psr: Callable[[list[str]], int] | None = None,
              log: Callable[[str], None] = print) -> dict[str, Any]:
    """Runs (or resumes) the whole reproduction and writes results.json, report.md and the PNGs."""
    from psr_eval.sim.tasks import TASK_NAMES
    from psr_train.config import preset, requires_checkpoint

    bad = [t for t in tasks if t not in TASK_NAMES]
    if bad or not tasks:
        raise ConfigError(f"--tasks {','.join(tasks)}: unknown {bad}; available: {list(TASK_NAMES)}")
    if pi05 is None and requires_checkpoint(budget.preset, preset(budget.preset, "stage1")):
        raise ConfigError(f"budget {budget.name} trains preset {budget.preset}: pass --pi05 PARAMS_DIR (an openpi checkpoint)")
    if tokenizer is not None:
        tok = pathlib.Path(tokenizer).expanduser()
        if not tok.is_file():
            raise ConfigError(f"--tokenizer {tokenizer}: no such file")
        tokenizer = str(tok.resolve())
    elif preset(budget.preset, "stage1").requires_tokenizer:
        raise ConfigError(f"budget {budget.name} trains preset {budget.preset}, whose pi0.5 embeds PaliGemma's "
                          f"vocabulary: pass --tokenizer PATH (PaliGemma's SentencePiece model, the file openpi "
                          f"downloads as paligemma_tokenizer.model)")
    out = pathlib.Path(out).expanduser().resolve()
    _pin(out, budget, pi05)
    steps = plan(budget, tasks, out, pi05, tokenizer=tokenizer)
    t0 = time.perf_counter()
    counts = run_steps(steps, out, psr=psr, log=log)
    results = collect(budget, tasks, out, steps)
    results["this_invocation"] = {**counts, "wall_s": time.perf_counter() - t0}
    figs = write_report(results, out)
    results["figures"] = [str(p) for p in figs]
    tmp = out / (RESULTS + ".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    os.replace(tmp, out / RESULTS)
    log(f"wrote {out / REPORT} and {out / RESULTS} ({counts['ran']} steps run, {counts['skipped']} skipped)")
    return results


# -------------------------------------------------------------------------------------------------
# CLI


def _main(args: argparse.Namespace) -> int:
    budget = get_budget(args.budget)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if args.compile_cache != "none":
        import jax
        from psr_eval.programs.demo import default_compile_cache

        cache = args.compile_cache or default_compile_cache()
        pathlib.Path(cache).mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", cache)
    reproduce(budget, tasks, args.out, pi05=args.pi05, tokenizer=args.tokenizer, log=lambda s: print(s, flush=True))
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("reproduce", help="the paper's tables on the sim suite: data, Stage 1, every method and "
                                                "ablation, offline and closed-loop evaluation, report",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", required=True, help=f"{', '.join(BUDGETS)}")
    p.add_argument("--tasks", required=True, help="comma-separated sim tasks, e.g. plug_insertion,press_fit_assembly")
    p.add_argument("--out", required=True, help="reproduction directory (rerun the same command to resume)")
    p.add_argument("--pi05", default=None, help="openpi params/ directory (needed by the paper budget)")
    p.add_argument("--tokenizer", default=None, help="PaliGemma's SentencePiece model (openpi's "
                   "paligemma_tokenizer.model; needed by the paper budget), passed to every run as data.tokenizer")
    p.add_argument("--compile-cache", default=None, help="persistent XLA compilation cache directory (default "
                   "$JAX_COMPILATION_CACHE_DIR or ~/.cache/psr-jax/xla; 'none' disables it)")
    p.set_defaults(func=_main)


if __name__ == "__main__":
    from psr_eval.programs.cli import main

    sys.exit(main(["reproduce", *sys.argv[1:]]))
