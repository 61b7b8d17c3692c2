"""`psr reproduce`: the paper's comparisons on the sim suite, from data to tables, with one command.

    psr reproduce --budget smoke|cpu|paper --tasks T1,T2,... --out DIR [--train-seeds N] [--pi05 PARAMS_DIR]
                  [--tokenizer MODEL]

For every task, in this order (each step is the `psr` command itself, run in this process):

  data            psr sim generate                      train / held-out split by whole episodes
  then for every training seed k = 0..N-1 (`--train-seeds`; seed k > 0 under DIR/<task>/seed<k>/):
  stage1          psr train stage1                      the seed's own Stage 1 (PSR-VLA and its ablations)
  stage1_eval     psr eval stage1                       Stage-1 MSE vs persistence (the Stage-1 table)
  <run>           psr train stage2 --method M           the same Stage-2 budget for every run (RUNS below)
  <run>/actions   psr eval actions                      action MSE / L1 over complete held-out episodes
  <run>/closed_loop  psr sim eval --policy <run>/policy `trials` episodes per method on one fixed seed schedule
  <run>/knockout_touch  ... --knockout effort,ft        the touch-using methods on the same episodes, all touch
                                                        stuck at its first-step value (TOUCH_METHODS)
  and once per task:
  reference/*     psr sim eval --policy <kind>          every scripted kind (`references()`): the privileged
                                                        expert, the best policy without touch, the open-loop
                                                        expert, a policy that never moves
  reference/scripted_noise_<s>mrad                      the expert with known arm-joint target errors
                  psr sim eval --action-noise           (the error budget, Budget.action_noise_mrad)

Seed k > 0 trains with `--set seed=k data.seed=k` (its own initialisation, per-step keys and data order) and,
where the preset draws pi0.5 from a seed (`sim`), `pi05_seed=k`; seed 0 is the presets' own seeds, so a
single-seed directory keeps its layout. Table II's ablations are trained for seed 0 on `Budget.ablation_tasks`.

then DIR/results.json, DIR/report.md (Table I: closed-loop successes pooled over the training seeds with
95% Wilson intervals, each seed's successes, which pairs separate and where PSR-VLA stands against pi05;
the knockout table; the references; Table II: the ablations' action MSE / L1; the Stage-1 table of every
seed; the error budget next to every learned run's held-out arm-joint RMSE in radians; every seed range and
what it was used for) and PNG bar charts.

Resume. Each finished step leaves DIR/<task>/steps/<step>.json (its command, wall time, load); a rerun
skips every step whose record holds the same command, so an interrupted reproduction continues where it
stopped (a half-trained run resumes from its own checkpoints: `psr train` without `--fresh`). DIR/reproduce.json
pins the budget: a rerun with another budget is an error, more tasks or training seeds are fine. Several
processes may run the same command on one DIR at once and share its steps (a lock per step, each step after
the steps it needs; `run_steps`): the cpu budget is sized for two.

The closed-loop seed schedule is fixed before any evaluation: episode i of every method on a task uses
seed `eval_seed + i` (50000 + i; `seed_ranges` lists what every other range was used for), and
every trial counts.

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
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from psr_train.knockout import TOUCH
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
    # Closed-loop episode i uses eval_seed + i, far from the demonstrations' seeds. 50000 + i is the schedule
    # fixed before any run of the learned methods; SEED_RANGES says what every other range was used for.
    eval_seed: int = 50_000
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
    # The tasks the ablations are trained on (None: every task). They are trained for the first training
    # seed only (Table II is one run per ablation, as in the paper), on the same data and Stage 1 as it.
    ablation_tasks: tuple[str, ...] | None = None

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

    def runs(self, task: str | None = None, train_seed: int = 0) -> tuple[RunSpec, ...]:
        """The Stage-2 runs of this budget on `task` for training seed `train_seed`: every RUNS entry, or
        Table I's methods alone (no ablations at this budget, on this task, or for a later seed)."""
        return RUNS if self.has_ablations(task, train_seed) else tuple(r for r in RUNS if r.closed_loop)

    def has_ablations(self, task: str | None = None, train_seed: int = 0) -> bool:
        """Whether Table II's ablations are trained on `task` (None: on any task) for `train_seed`."""
        if not self.ablations or train_seed != 0:
            return False
        return task is None or self.ablation_tasks is None or task in self.ablation_tasks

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
    """Table I on the three sim tasks over `--train-seeds 3` within 6 hours on 2 CPU cores (two `psr
    reproduce` processes sharing one --out; docs/reproduce.md has the estimate): the `sim` preset (a
    CPU-sized pi0.5 at the cameras' native 64 px, 16 tokens each; all runs of a task and training seed start
    from the same pi0.5 drawn from that seed), 120 DART demonstrations per task (5 mrad, 96 train / 24 held
    out), Stage 1 1000 steps, every method's Stage 2 750 steps at batch 32 with the preset's rates (3e-4 peak,
    cosine to 3e-5; README "The sim recipe" has the sweep they were chosen on: held-out action error is flat
    from ~500 to 1000 steps of 32 windows on 96 demonstrations, 0.203 / 0.205 / 0.208 at 500 / 750 / 1000,
    measured at p = k = 10), 40 closed-loop episodes per method, task and training seed, replanning every 5
    actions, at the paper's horizons p = k = 30 (1.0 s; `_paper_horizons`). The PSR-VLA ablations (Table II)
    on plug_insertion only, for the first training seed.
    Written out, not read from `psr demo`'s defaults, so that a finished reproduction stays valid when the
    demo is retuned.

    History: the `sim_tiny` preset (cameras upsampled to 224 px, 3.4 s a step) at 24 clean demonstrations,
    120 steps at 1e-2 and batch 4 (the second cpu reproduction), and at 1e-3 for 40 steps (the first): every
    learned run's held-out action MSE was worse than the zero action's and every learned closed-loop episode
    failed."""
    return Budget(name="cpu", preset="sim", episodes=120, heldout_fraction=0.2, image_size=64, steps_stage1=1000,
                  steps_stage2=750, set_stage1=(*_NO_TRAIN_EVAL, *_paper_horizons()),
                  set_stage2=(*_NO_TRAIN_EVAL, *_paper_horizons()), trials=40,
                  replan_interval=5, eval_stride=20, action_noise_mrad=(2.0, 5.0, 10.0, 20.0), inject_noise=0.005,
                  ablation_tasks=("plug_insertion",))


def _smoke() -> Budget:
    """Every path with a few steps (CI): tiny data, 2-3 training steps, 2 short closed-loop episodes. Its
    episodes run on design seeds (20000 + i), so that tests never touch the evaluation schedule 50000 + i."""
    quick = ("data.prefetch=0", "optimizer.warmup_steps=1", "data.eval_batches=0")
    return Budget(name="smoke", preset="sim_tiny", episodes=4, heldout_fraction=0.25, image_size=32, steps_stage1=3,
                  steps_stage2=2, set_stage1=quick, set_stage2=(*quick, "eval_flow_steps=2"), trials=2,
                  replan_interval=10, max_sim_steps=10, eval_stride=25, action_noise_mrad=(5.0,), eval_seed=DESIGN_SEED)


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
# The methods that read touch (psr_jax.methods: forcevla the F/T, forcevla2 and psr_vla F/T and efforts); each is
# evaluated again with all touch knocked out (`psr sim eval --knockout`, psr_train.knockout.TOUCH).
TOUCH_METHODS: tuple[str, ...] = ("forcevla", "forcevla2", "psr_vla")
KNOCKOUT = "knockout_touch"  # the knockout step's and result's name


def references() -> tuple[str, ...]:
    """The reference policies: every scripted kind `psr sim eval --policy` has (the privileged expert, the
    best policy without touch where it exists, the open-loop expert, and `hold`), read where they are defined."""
    from psr_eval.sim.experts import POLICY_KINDS

    return tuple(POLICY_KINDS)


def train_seed_prefix(seed: int) -> str:
    """Step-name and directory prefix of training seed `seed`: "" for seed 0 (the layout of a single-seed
    reproduction, so such a directory stays readable), "seed<k>/" otherwise."""
    return "" if seed == 0 else f"seed{seed}/"


# What every seed range of the suite was used for (results.json "seed_ranges", report.md). Closed-loop seeds
# are only ever evaluated, never tuned on; designs and recipes were chosen on design seeds and held-out windows.
DEMO_SEED = 1_000  # psr demo's closed loop
OLD_EVAL_SEED = 10_000  # the earlier reproductions' evaluation schedule; its results informed the task design
DESIGN_SEED = 20_000  # task designs and references (goals checked here); the smoke budget's episodes
RECIPE_SEED = 30_000  # the sim recipe's closed-loop checks (README "The sim recipe")


# -------------------------------------------------------------------------------------------------
# Steps and their records


@dataclasses.dataclass(frozen=True)
class Step:
    task: str
    name: str  # e.g. "data", "stage1", "psr_vla/train", "psr_vla/actions", "reference/scripted"
    argv: tuple[str, ...]  # the psr command, without "psr"
    needs: tuple[str, ...] = ()  # the steps of the same task whose outputs it reads (all earlier in the plan)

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
         tokenizer: str | None = None, train_seeds: int = 1) -> list[Step]:
    """Every step of the reproduction, in execution order (commands only; nothing runs). `tokenizer`
    (`--tokenizer`, PaliGemma's SentencePiece model) reaches every training run as data.tokenizer.
    `train_seeds` (`--train-seeds`): every Table I method (and PSR-VLA's Stage 1) is trained once per seed
    0..N-1, each seed under train_seed_prefix(seed); the closed-loop schedule is the same for every seed."""
    from psr_eval.sim.tasks import get_task

    if train_seeds < 1:
        raise ConfigError(f"--train-seeds must be >= 1, got {train_seeds}")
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
        for seed in range(train_seeds):
            pre = train_seed_prefix(seed)
            seed_sets = _seed_sets(b, seed, pi05)
            s1 = root / pre / "stage1"
            steps.append(Step(task, f"{pre}stage1", _train(b, data, pi05_flag, "stage1", s1, b.steps_stage1,
                                                           (*b.set_stage1, *tok_set, *seed_sets), ()), ("data",)))
            steps.append(Step(task, f"{pre}stage1_eval", ("eval", "stage1", "--run", str(s1), "--data", data,
                                                          "--out", str(root / pre / "stage1_eval")), (f"{pre}stage1",)))
            for r in b.runs(task, seed):
                run_dir = root / pre / r.name
                extra = ["--method", r.method, "--init", str(s1) if r.stage1_init else "none"]
                train = f"{pre}{r.name}/train"
                steps.append(Step(task, train, _train(b, data, pi05_flag, "stage2", run_dir,
                                                      b.stage2_steps(get_task(task).difficulty),
                                                      (*b.set_stage2, *tok_set, *r.sets, *seed_sets), extra),
                                  ("data", f"{pre}stage1") if r.stage1_init else ("data",)))
                steps.append(Step(task, f"{pre}{r.name}/actions", (
                    "eval", "actions", "--policy", str(run_dir / POLICY), "--data", data, "--stride", str(b.eval_stride),
                    "--seed", "0", "--out", str(run_dir / "actions.json")), (train,)))
                if r.closed_loop:
                    steps.append(Step(task, f"{pre}{r.name}/closed_loop", _sim_eval(
                        b, task, str(run_dir / POLICY), run_dir / "closed_loop.json"), (train,)))
                if r.closed_loop and r.name in TOUCH_METHODS:  # the same episodes without touch
                    steps.append(Step(task, f"{pre}{r.name}/{KNOCKOUT}", (
                        *_sim_eval(b, task, str(run_dir / POLICY), run_dir / f"{KNOCKOUT}.json"),
                        "--knockout", ",".join(TOUCH)), (train,)))
        for ref in references():
            steps.append(Step(task, f"reference/{ref}", _sim_eval(b, task, ref, root / "reference" / f"{ref}.json")))
        for sigma in b.action_noise_mrad:
            name = noise_reference(sigma)
            steps.append(Step(task, f"reference/{name}", (*_sim_eval(b, task, "scripted", root / "reference" / f"{name}.json"),
                                                           "--action-noise", f"{sigma / 1e3:g}")))
    return steps


def _seed_sets(b: Budget, seed: int, pi05: str | None) -> tuple[str, ...]:
    """The --set of training seed `seed` (none for seed 0: the preset's own seeds): its own initialisation of
    the new parameters and per-step keys (`seed`), its own data order (`data.seed`) and, where the preset
    draws pi0.5 from a seed instead of reading a checkpoint, its own pi0.5 (`pi05_seed`; PSR-VLA's Stage 2
    reads the pi0.5 of its seed's Stage 1, so every method of one seed starts from the same pi0.5)."""
    from psr_train.config import preset

    if seed == 0:
        return ()
    sets = [f"seed={seed}", f"data.seed={seed}"]
    if pi05 is None and preset(b.preset, "stage2").pi05_seed is not None:
        sets.append(f"pi05_seed={seed}")
    return tuple(sets)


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
    added = ("steps_stage2_easy", "decay_steps", "inject_noise", "ablations", "ablation_tasks")
    return {f.name: f.default for f in dataclasses.fields(Budget) if f.name in added}


def _finished(out: pathlib.Path, step: Step) -> dict[str, Any] | None:
    """The step's record when it holds this step's command (a finished step), else None."""
    record = _record_path(out, step)
    try:
        done = json.loads(record.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return done if isinstance(done, dict) and done.get("argv") == list(step.argv) else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_EMPTY_LOCK_S = 60.0  # a lock file still without its holder after this long was left by a killed process


def _try_lock(path: pathlib.Path) -> dict[str, Any] | None:
    """Takes the lock file `path` (None: taken); else returns its holder. A lock left by a process of this
    host that no longer runs (killed, machine restarted) is taken over."""
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                holder = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                holder = {}  # being written this instant (or left empty by a process killed right then)
            try:
                unreadable_for = time.time() - path.stat().st_mtime if not holder else 0.0
            except OSError:
                unreadable_for = 0.0
            if unreadable_for > _EMPTY_LOCK_S or (
                    holder.get("host") == me["host"] and isinstance(holder.get("pid"), int)
                    and holder["pid"] != me["pid"] and not _alive(holder["pid"])):
                path.unlink(missing_ok=True)  # stale: its process is gone
                continue
            return holder or {"pid": None, "host": None}
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return None
    return {"pid": None, "host": None}


def run_steps(steps: Sequence[Step], out: pathlib.Path, *, psr: Callable[[list[str]], int] | None = None,
              log: Callable[[str], None] = print, poll_s: float = 10.0) -> dict[str, int]:
    """Runs every step whose record is missing or names another command; returns {"ran": n, "skipped": m}
    (skipped: finished before, or by another process).

    Several processes may run the same plan on one DIR at once (the cpu budget's "two processes"): a step
    is run by the process that takes its lock (DIR/<task>/steps/<step>.lock), only once every step it needs
    has its record; a process with nothing to run waits for the others' steps, so every process returns
    when the whole plan is finished. An interrupted process leaves no record and releases its locks (a
    killed one's locks are taken over by the next process of the same host)."""
    if psr is None:
        from psr_eval.programs.cli import main as psr
    index = {(s.task, s.name): i for i, s in enumerate(steps, 1)}
    for s in steps:
        missing = [n for n in s.needs if index.get((s.task, n), len(steps) + 1) >= index[(s.task, s.name)]]
        if missing:
            raise ValueError(f"step {s.task} {s.name} needs {missing}, which are not earlier in the plan")
    pending = list(steps)
    done: set[tuple[str, str]] = set()
    ran = skipped = 0
    waiting_on: str | None = None
    while pending:
        progressed = False
        for step in list(pending):
            head = f"[{index[(step.task, step.name)]}/{len(steps)}] {step.task} {step.name}"
            prior = _finished(out, step)
            if prior is not None:
                log(f"{head}: done before ({prior.get('wall_s', float('nan')):.0f} s), skipped")
                skipped += 1
                pending.remove(step)
                done.add((step.task, step.name))
                progressed = True
                break
            if any((step.task, n) not in done for n in step.needs):
                continue
            record = _record_path(out, step)
            lock = record.with_suffix(".lock")
            holder = _try_lock(lock)
            if holder is not None:
                what = f"{step.task} {step.name} (pid {holder.get('pid')} on {holder.get('host')}; {lock})"
                if waiting_on != what:
                    log(f"{head}: running in another process, waiting for it: {what}")
                    waiting_on = what
                continue
            try:
                if _finished(out, step) is not None:  # finished by another process since the first look
                    continue
                log(f"{head}: {step.command}   (load average {_load():.2f})")
                t0, load0 = time.perf_counter(), _load()
                rc = psr(list(step.argv))
                if rc != 0:
                    raise ReproduceError(f"step {step.task} {step.name} failed (exit {rc}): {step.command}; fix it "
                                         f"and rerun the same psr reproduce command to continue")
                wall = time.perf_counter() - t0
                tmp = record.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_text(json.dumps({"argv": list(step.argv), "command": step.command, "wall_s": wall,
                                           "load_avg_1m": [load0, _load()], "finished": time.time(),
                                           "pid": os.getpid()}, indent=1) + "\n")
                os.replace(tmp, record)  # atomic: a record exists only for a finished step
                log(f"    -> {wall:.1f} s")
                ran += 1
                pending.remove(step)
                done.add((step.task, step.name))
            finally:
                lock.unlink(missing_ok=True)
            progressed = True
            break
        if pending and not progressed:  # every runnable step is another process's: wait for one to finish
            time.sleep(poll_s)
    return {"ran": ran, "skipped": skipped}


# -------------------------------------------------------------------------------------------------
# Results


def _read(path: pathlib.Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ReproduceError(f"{path} is missing: rerun psr reproduce to finish the reproduction") from None


def _closed_cell(closed: Mapping[str, Any]) -> dict[str, Any]:
    wins = sum(bool(t["success"]) for t in closed["trials"])
    return {"successes": wins, "trials": len(closed["trials"]), "success_rate": closed["success_rate"],
            "wilson95": closed["wilson95"], "seeds": [t["seed"] for t in closed["trials"]],
            "failures": _failure_counts(closed["trials"])}


def collect(budget: Budget, tasks: Sequence[str], out: pathlib.Path, steps: Sequence[Step], *,
            train_seeds: int = 1) -> dict[str, Any]:
    """results.json from the finished steps' outputs. Table I pools each method's episodes over the training
    seeds (`table_i`; `table_i_per_seed` holds each seed's successes)."""
    from psr_eval.offline import success_table

    runs: dict[str, dict[str, Any]] = {}
    stage1: dict[str, Any] = {}
    stage1_by_seed: dict[str, dict[str, Any]] = {}
    ref_by_task: dict[str, dict[str, Any]] = {}
    counts: dict[str, dict[str, tuple[int, int]]] = {m: {} for m in METHOD_ROWS}
    per_seed: dict[str, dict[str, dict[str, list[int]]]] = {m: {} for m in METHOD_ROWS}
    ko_counts: dict[str, dict[str, tuple[int, int]]] = {m: {} for m in METHOD_ROWS if m in TOUCH_METHODS}
    full_counts: dict[str, dict[str, tuple[int, int]]] = {m: {} for m in ko_counts}
    ref_counts: dict[str, dict[str, tuple[int, int]]] = {r: {} for r in references()}
    noise_counts: dict[str, dict[str, tuple[int, int]]] = {f"{x:g} mrad": {} for x in budget.action_noise_mrad}

    def add(table: dict[str, dict[str, tuple[int, int]]], row: str, task: str, cell: Mapping[str, Any]) -> None:
        s, n = table[row].get(task, (0, 0))
        table[row][task] = (s + cell["successes"], n + cell["trials"])

    for task in tasks:
        root = out / task
        runs[task], stage1_by_seed[task] = {}, {}
        for seed in range(train_seeds):
            pre = train_seed_prefix(seed)
            stage1_by_seed[task][str(seed)] = _read(root / pre / "stage1_eval" / "stage1.json")["targets"]
            for r in budget.runs(task, seed):
                run_dir = root / pre / r.name
                result = _read(run_dir / RESULT)
                actions = _read(run_dir / "actions.json")
                entry: dict[str, Any] = {
                    "run": r.name, "train_seed": seed, "method": r.method, "ablation": r.ablation,
                    "run_dir": str(run_dir), "init": "stage1" if r.stage1_init else "none",
                    "sets": list(r.sets), "num_params": result.get("num_params"),
                    "steps": result.get("steps"), "train_wall_s": result.get("wall_s"),
                    "final_loss": (result.get("final") or {}).get("loss"),
                    "actions": {k: actions[k] for k in ("mse", "l1", "count", "episodes", "windows", "stride", "seed")
                                if k in actions},
                    "zero_action": actions.get("zero_action"),
                    "arm_rmse_rad": _arm_rmse(actions),
                }
                if r.closed_loop:
                    entry["closed_loop"] = cell = _closed_cell(_read(run_dir / "closed_loop.json"))
                    add(counts, r.name, task, cell)
                    row = per_seed[r.name].setdefault(task, {"successes": [], "trials": []})
                    row["successes"].append(cell["successes"])
                    row["trials"].append(cell["trials"])
                    if r.name in ko_counts:
                        ko = _read(run_dir / f"{KNOCKOUT}.json")
                        entry[KNOCKOUT] = {**_closed_cell(ko), "knockout": ko.get("knockout")}
                        add(ko_counts, r.name, task, entry[KNOCKOUT])
                        add(full_counts, r.name, task, cell)
                runs[task][f"{pre}{r.name}"] = entry
        stage1[task] = stage1_by_seed[task]["0"]
        ref_by_task[task] = {}
        for ref in references():
            closed = _read(root / "reference" / f"{ref}.json")
            wins = sum(bool(t["success"]) for t in closed["trials"])
            ref_counts[ref][task] = (wins, len(closed["trials"]))
            ref_by_task[task][ref] = {"successes": wins, "trials": len(closed["trials"]),
                                     "failures": _failure_counts(closed["trials"])}
        for sigma in budget.action_noise_mrad:
            closed = _read(root / "reference" / f"{noise_reference(sigma)}.json")
            noise_counts[f"{sigma:g} mrad"][task] = (sum(bool(t["success"]) for t in closed["trials"]), len(closed["trials"]))
    table_i = success_table(counts)
    ablation_tasks = [t for t in tasks if budget.has_ablations(t)]
    table_ii = {a: {t: {"mse": runs[t][a]["actions"]["mse"], "l1": runs[t][a]["actions"]["l1"]} for t in ablation_tasks}
                for a in ABLATION_ROWS} if ablation_tasks else {}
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
        "train_seeds": list(range(train_seeds)),
        "seed_schedule": {t: budget.seeds() for t in tasks},
        "seed_ranges": seed_ranges(budget, train_seeds),
        "methods": list(METHOD_ROWS),
        "ablations": [r.ablation or "full" for r in RUNS if r.name in ABLATION_ROWS] if ablation_tasks else [],
        "ablation_tasks": ablation_tasks,
        "runs": runs,
        "table_i": table_i,
        "table_i_per_seed": per_seed,
        "comparisons": comparisons(table_i, tasks),
        KNOCKOUT: knockout_table(full_counts, ko_counts),
        "references": {"table": success_table(ref_counts), "by_task": ref_by_task},
        "table_ii": table_ii,
        "error_budget": {"sigma_mrad": list(budget.action_noise_mrad), "table": success_table(noise_counts)
                         if noise_counts else {}},
        "stage1": stage1,
        "stage1_by_seed": stage1_by_seed,
        "spread": spread(table_i, tasks),
        "step_wall_s": walls,
        "total_step_wall_s": float(sum(w for w in walls.values() if w is not None)),
        # First step's start to last step's end (less than the sum when steps ran in parallel processes,
        # more when a rerun resumed later).
        "wall_clock_span_s": float(max(e for _, e in spans) - min(b for b, _ in spans)) if spans else None,
    }


def seed_ranges(budget: Budget, train_seeds: int) -> list[dict[str, Any]]:
    """Every seed range of the suite and what it was used for, this reproduction's own ranges first."""
    first, last = budget.eval_seed, budget.eval_seed + budget.trials - 1
    return [
        {"seeds": f"{first}..{last}", "used_for": "this reproduction's closed-loop evaluation (episode i: seed "
                                                  f"{first} + i), the same for every method, reference and training seed"},
        {"seeds": f"{budget.data_seed}+attempt", "used_for": f"the {budget.episodes} expert demonstrations per task "
                                                             "(`psr sim generate --seed`; failed attempts skipped)"},
        {"seeds": "held-out split", "used_for": f"{budget.heldout_fraction:.0%} of each task's demonstrations, whole "
                                                "episodes: Stage-1 and action error (`psr eval stage1`, `psr eval "
                                                "actions`), and the recipe's choices"},
        {"seeds": f"0..{train_seeds - 1}", "used_for": "training seeds: each one's Stage-2 initialisation and key "
                                                       "(`seed`), data order (`data.seed`), drawn pi0.5 (`pi05_seed`, "
                                                       "presets without a checkpoint) and PSR-VLA's own Stage 1"},
        {"seeds": f"{DESIGN_SEED}+i", "used_for": "task design and the reference goals (design seeds); the smoke "
                                                  "budget's episodes"},
        {"seeds": f"{RECIPE_SEED}+i", "used_for": "the sim recipe's closed-loop checks"},
        {"seeds": f"{OLD_EVAL_SEED}+i", "used_for": "the earlier reproductions' evaluation; its results informed the "
                                                    "task design, so it is not an evaluation schedule any more"},
        {"seeds": f"{DEMO_SEED}+i", "used_for": "`psr demo`'s closed loop"},
    ]


def comparisons(table_i: Mapping[str, Mapping[str, Any]], tasks: Sequence[str]) -> dict[str, Any]:
    """Per task and overall: which method pairs separate (non-overlapping Wilson intervals), and whether
    PSR-VLA is ahead of pi05 (its success rate higher) and separated from it."""
    from psr_eval.offline import intervals_overlap

    out: dict[str, Any] = {"pairs": {}, "psr_vla_vs_pi05": {}}
    names = list(table_i)
    for col in (*tasks, "overall"):
        out["pairs"][col] = [{"a": a, "b": b, "separated": not intervals_overlap(table_i[a][col], table_i[b][col])}
                             for i, a in enumerate(names) for b in names[i + 1:]]
        if "psr_vla" in table_i and "pi05" in table_i:
            p, q = table_i["psr_vla"][col], table_i["pi05"][col]
            out["psr_vla_vs_pi05"][col] = {"psr_vla": p["success_rate"], "pi05": q["success_rate"],
                                           "ahead": p["success_rate"] > q["success_rate"],
                                           "separated": not intervals_overlap(p, q)}
    return out


def knockout_table(full: Mapping[str, Mapping[str, tuple[int, int]]],
                   knocked: Mapping[str, Mapping[str, tuple[int, int]]]) -> dict[str, Any]:
    """Each touch-using method as trained and with all touch knocked out, on the same episodes (pooled over
    training seeds): both cells and the drop in percentage points (positive: touch helped)."""
    from psr_eval.offline import success_table

    a, k = success_table(full), success_table(knocked)
    return {"streams": list(TOUCH), "table": k,
            "drop_points": {m: {c: 100 * (a[m][c]["success_rate"] - k[m][c]["success_rate"]) for c in a[m]} for m in a},
            "full": a}


def step_kind(step: Step) -> str:
    """What a step does, whatever its task, training seed and method: data, stage1, stage1_eval, train,
    actions, closed_loop (also the knockout), reference (the scripted policies)."""
    name = step.name
    if name.startswith("reference/"):
        return "reference"
    last = name.rsplit("/", 1)[-1]
    return "closed_loop" if last == KNOCKOUT else last


def estimate_wall(steps: Sequence[Step], budget: Budget, measured: Mapping[str, Any], *,
                  processes: int = 2) -> dict[str, Any]:
    """The wall time of `steps` from a finished reproduction's results.json (`measured`): each step costs the
    mean measured wall time of its kind (over every task and method there), training steps scaled by their
    step count over the measured budget's; the sum shared evenly by `processes` processes on one DIR."""
    from psr_eval.sim.tasks import get_task

    mb = measured["budget"]
    per_kind: dict[str, list[float]] = {}
    for key, wall in measured["step_wall_s"].items():
        if wall is None:
            continue
        task, name = key.split(" ", 1)
        kind = step_kind(Step(task, name, ()))
        scale = 1.0
        if kind == "train":
            scale = 1.0 / (mb.get("steps_stage2_easy") or mb["steps_stage2"] if get_task(task).difficulty == "easy"
                           else mb["steps_stage2"])
        elif kind == "stage1":
            scale = 1.0 / mb["steps_stage1"]
        per_kind.setdefault(kind, []).append(wall * scale)
    mean = {k: sum(v) / len(v) for k, v in per_kind.items()}
    by_kind: dict[str, float] = {}
    for s in steps:
        kind = step_kind(s)
        cost = mean[kind]
        if kind == "train":
            cost *= budget.stage2_steps(get_task(s.task).difficulty)
        elif kind == "stage1":
            cost *= budget.steps_stage1
        by_kind[kind] = by_kind.get(kind, 0.0) + cost
    total = sum(by_kind.values())
    return {"steps": len(steps), "by_kind_s": by_kind, "total_step_s": total, "processes": processes,
            "wall_s": total / processes}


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

    n_seeds = len(results.get("train_seeds", [0]))
    figs = [plots.plot_success_rates(out / "success_rates.png", results["table_i"],
                                     title=f"closed loop, {results['budget']['trials']} trials per cell and training "
                                           f"seed, {n_seeds} seed(s) (budget {results['budget']['name']})")]
    if results["table_ii"]:
        figs.append(plots.plot_ablations(out / "ablations.png", results["table_ii"],
                                         title="held-out action error (normalized), PSR-VLA ablations"))
    table_ii = (report.table_ii(results["table_ii"]) if results["table_ii"] else
                "Not run at this budget (`Budget.ablations` is off: its Stage-2 time goes to the four methods).")
    if results["table_ii"]:
        table_ii += (f"\n\nTrained on {', '.join(results['ablation_tasks'])} for training seed 0 only (one run per "
                     "ablation, as the paper's Table II); the psr_vla row is that seed's run.")
    b = results["budget"]
    lines = [f"# Reproduction on the sim suite (budget `{b['name']}`)", "",
             f"Tasks: {', '.join(results['tasks'])}. Training preset `{b['preset']}`; {b['episodes']} demonstrations "
             f"per task ({b['heldout_fraction']:.0%} held out by episode); Stage 1 {b['steps_stage1']} steps, every "
             f"Stage-2 run {b['steps_stage2']} steps"
             + (f" ({b['steps_stage2_easy']} on easy tasks)" if b.get("steps_stage2_easy") else "")
             + f". Training seeds {_seed_list(results)} (each its own Stage-2 initialisation, data order and, for "
             "PSR-VLA, its own Stage 1). Closed loop: "
             f"{b['trials']} episodes per method, task and training seed on seeds "
             f"{b['eval_seed']}..{b['eval_seed'] + b['trials'] - 1} (fixed before evaluation, every trial counted), "
             f"replanning every {b['replan_interval']} actions. Wall clock from the first step's start to the last "
             f"step's end: {_minutes(results.get('wall_clock_span_s'))}; sum of the steps' wall times "
             f"{results['total_step_wall_s'] / 60:.1f} min (steps of several `psr reproduce` processes may overlap).",
             "",
             "## Table I: closed-loop success (95% Wilson intervals)", "",
             f"Each cell pools the method's episodes over its {n_seeds} training seed(s) (the intervals treat them as "
             "independent draws; the per-seed successes below show how far another training seed moves a method).",
             "", report.table_i(results["table_i"]), "",
             "Per training seed:", "", report.per_seed_table(results["table_i_per_seed"]), "",
             *_comparison_text(results), "",
             "## Knockout: the touch-using methods without touch", "",
             f"The same runs on the same episodes with `--knockout {','.join(results[KNOCKOUT]['streams'])}` (every "
             "touch input stuck at its first-step, pre-contact value; docs/evaluation.md), pooled over the training "
             "seeds; drop = as trained minus knocked out, in percentage points:", "",
             report.knockout_table(results[KNOCKOUT]), "",
             "## References", "",
             "Reference policies on the same seeds (not learned: " + ", ".join(
                 f"`{r}` ({_REFERENCE_NOTES.get(r, 'a scripted policy')})" for r in results["references"]["table"])
             + "):", "",
             report.table_i(results["references"]["table"]), "",
             *(f"- {line}" for line in report.separations(results["references"]["table"])), "",
             _spread_text(results), "",
             *_error_budget_text(results),
             "## Table II: PSR-VLA ablations, held-out action error (normalized action space, action-mask dims)", "",
             table_ii, "",
             "All runs (every method), held-out action MSE / L1 next to the zero action:", "",
             _all_runs_table(results), "",
             "## Stage 1: held-out forecasting error vs persistence", "",
             report.stage1_table(_stage1_rows(results)), "",
             "## Seeds: every range and what it was used for", "",
             "Task designs and recipes were chosen on design seeds and held-out windows only; the evaluation schedule "
             "was fixed before any run and is only evaluated.", "", report.seed_table(results["seed_ranges"]), "",
             "## Figures", "", *(f"![{p.stem}]({p.name})" for p in figs), ""]
    tmp = out / f"{REPORT}.{os.getpid()}.tmp"
    tmp.write_text("\n".join(lines))
    os.replace(tmp, out / REPORT)
    return figs


_REFERENCE_NOTES = {"scripted": "the expert with privileged perception and touch",
                    "proprio": "the strongest scripted policy without touch: joint state and coarse perception",
                    "blind": "the expert open loop, without touch or joint feedback",
                    "hold": "commands its start pose all episode"}


def _seed_list(results: Mapping[str, Any]) -> str:
    seeds = results.get("train_seeds", [0])
    return f"{seeds[0]}..{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def _stage1_rows(results: Mapping[str, Any]) -> dict[str, Any]:
    """The Stage-1 table's rows: every task for every training seed (a seed's own Stage 1), seed 0 unlabelled."""
    by_seed = results.get("stage1_by_seed") or {t: {"0": v} for t, v in results["stage1"].items()}
    return {(task if seed == "0" else f"{task} (seed {seed})"): targets
            for task, seeds in by_seed.items() for seed, targets in seeds.items()}


def _comparison_text(results: Mapping[str, Any]) -> list[str]:
    """Which method pairs separate, per task and overall, and where PSR-VLA stands against pi05."""
    comp = results["comparisons"]
    lines = ["Which method pairs separate (non-overlapping Wilson intervals of the pooled cells):", ""]
    for col, pairs in comp["pairs"].items():
        sep = [f"{p['a']} / {p['b']}" for p in pairs if p["separated"]]
        lines.append(f"- {col}: " + (", ".join(sep) if sep else "none"))
    lines.append("")
    for col, v in comp["psr_vla_vs_pi05"].items():
        verdict = "ahead of" if v["ahead"] else "not ahead of"
        sep = "intervals separate" if v["separated"] else "intervals overlap, so not a ranking"
        lines.append(f"- PSR-VLA vs pi05, {col}: PSR-VLA {100 * v['psr_vla']:.1f}% vs {100 * v['pi05']:.1f}%: "
                     f"{verdict} pi05 ({sep})")
    return lines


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
    rmse = {f"{t} {name}": run.get("arm_rmse_rad") for t in results["tasks"] for name, run in results["runs"][t].items()
            if run.get("run", name) in results["methods"]}  # every training seed's Table I runs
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
              tokenizer: str | None = None, train_seeds: int = 1, psr: Callable[[list[str]], int] | None = None,
              log: Callable[[str], None] = print) -> dict[str, Any]:
    """Runs (or resumes) the whole reproduction and writes results.json, report.md and the PNGs. Several
    processes may run it on one `out` at once: they share the steps (`run_steps`)."""
    from psr_eval.sim.tasks import TASK_NAMES
    from psr_train.config import preset, requires_checkpoint

    bad = [t for t in tasks if t not in TASK_NAMES]
    if bad or not tasks:
        raise ConfigError(f"--tasks {','.join(tasks)}: unknown {bad}; available: {list(TASK_NAMES)}")
    if train_seeds < 1:
        raise ConfigError(f"--train-seeds must be >= 1, got {train_seeds}")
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
    steps = plan(budget, tasks, out, pi05, tokenizer=tokenizer, train_seeds=train_seeds)
    t0 = time.perf_counter()
    counts = run_steps(steps, out, psr=psr, log=log)
    results = collect(budget, tasks, out, steps, train_seeds=train_seeds)
    results["this_invocation"] = {**counts, "wall_s": time.perf_counter() - t0}
    lock = out / "report.lock"  # processes sharing `out` finish together: one writes at a time
    while _try_lock(lock) is not None:
        time.sleep(1.0)
    try:
        figs = write_report(results, out)
        results["figures"] = [str(p) for p in figs]
        tmp = out / f"{RESULTS}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(results, indent=1) + "\n")
        os.replace(tmp, out / RESULTS)
    finally:
        lock.unlink(missing_ok=True)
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
    reproduce(budget, tasks, args.out, pi05=args.pi05, tokenizer=args.tokenizer, train_seeds=args.train_seeds,
              log=lambda s: print(s, flush=True))
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("reproduce", help="the paper's tables on the sim suite: data, Stage 1, every method and "
                                                "ablation, offline and closed-loop evaluation, report",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", required=True, help=f"{', '.join(BUDGETS)}")
    p.add_argument("--tasks", required=True, help="comma-separated sim tasks, e.g. plug_insertion,press_fit_assembly")
    p.add_argument("--out", required=True, help="reproduction directory (rerun the same command to resume)")
    p.add_argument("--train-seeds", type=int, default=1, metavar="N",
                   help="train every Table I method (and PSR-VLA's Stage 1) N times, seeds 0..N-1, each with its own "
                        "initialisation and data order; Table I pools them (default 1; the cpu budget is sized for 3)")
    p.add_argument("--pi05", default=None, help="openpi params/ directory (needed by the paper budget)")
    p.add_argument("--tokenizer", default=None, help="PaliGemma's SentencePiece model (openpi's "
                   "paligemma_tokenizer.model; needed by the paper budget), passed to every run as data.tokenizer")
    p.add_argument("--compile-cache", default=None, help="persistent XLA compilation cache directory (default "
                   "$JAX_COMPILATION_CACHE_DIR or ~/.cache/psr-jax/xla; 'none' disables it)")
    p.set_defaults(func=_main)


if __name__ == "__main__":
    from psr_eval.programs.cli import main

    sys.exit(main(["reproduce", *sys.argv[1:]]))
