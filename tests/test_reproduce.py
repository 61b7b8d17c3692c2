"""`psr reproduce`: the plan (every method and ablation under one Stage-2 budget, one seed schedule), the
budget pin, resuming without redoing finished steps, and (slow) the whole smoke reproduction."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import pytest
from psr_eval.programs import reproduce as rp
from psr_eval.programs.cli import main as psr


def _train_flags(argv: tuple[str, ...]) -> dict[str, list[str]]:
    flags: dict[str, list[str]] = {}
    for i, a in enumerate(argv):
        if a.startswith("--") and i + 1 < len(argv):
            flags.setdefault(a, []).append(argv[i + 1])
    return flags


def test_plan_trains_every_method_and_ablation_under_one_stage2_budget(tmp_path):
    budget = dataclasses.replace(rp.get_budget("cpu"), ablation_tasks=None)  # ablations on every task
    steps = rp.plan(budget, ["plug_insertion", "press_fit_assembly"], tmp_path, None)
    names = {(s.task, s.name) for s in steps}
    for task in ("plug_insertion", "press_fit_assembly"):
        for step in ("data", "stage1", "stage1_eval", "reference/scripted", "reference/blind", "reference/hold"):
            assert (task, step) in names
        for r in rp.RUNS:
            assert (task, f"{r.name}/train") in names and (task, f"{r.name}/actions") in names
            assert ((task, f"{r.name}/closed_loop") in names) == (r.name in ("pi05", "forcevla", "forcevla2", "psr_vla"))
    assert [r.name for r in rp.RUNS] == ["pi05", "forcevla", "forcevla2", "psr_vla", "no_stage1", "shared_z6",
                                         "reversed", "output_level"]
    assert {r.ablation for r in rp.RUNS} == {None, "no_stage1", "shared_z6", "reversed", "output_level"}

    trains = [s for s in steps if s.name.endswith("/train")]
    assert len(trains) == 16
    common = None
    for s in trains:
        f = _train_flags(s.argv)
        run = s.name.split("/")[0]
        spec = next(r for r in rp.RUNS if r.name == run)
        assert f["--method"] == [spec.method]
        assert f["--steps"] == [str(budget.steps_stage2)]
        assert "--fresh" not in s.argv  # an interrupted run resumes from its checkpoints
        if spec.stage1_init:
            assert f["--init"] == [str(tmp_path / s.task / "stage1")]
        else:
            assert f["--init"] == ["none"]
        base = [x for x in f["--set"] if x not in spec.sets]
        common = base if common is None else common
        assert base == common  # the same Stage-2 budget (rates, schedule) for every run
    assert [x for x in _train_flags(next(s for s in trains if s.name == "reversed/train").argv)["--set"]
            if x.startswith("injection.")] == ["injection.alignment=reversed"]

    # One seed schedule, fixed before evaluation, the same for every method and reference on a task.
    evals = [s for s in steps if s.argv[:2] == ("sim", "eval")]
    assert budget.action_noise_mrad == (2.0, 5.0, 10.0, 20.0)
    n_refs = len(rp.references())
    assert len(evals) == 2 * (4 + 3 + n_refs + 4)  # methods, touch knockouts, references, error budget
    for s in evals:
        f = _train_flags(s.argv)
        assert f["--seed"] == [str(budget.eval_seed)] and f["--episodes"] == [str(budget.trials)]
        assert f["--replan-interval"] == [str(budget.replan_interval)]
    # The error budget: the scripted expert with a known arm-joint target error (radians on the command line).
    noisy = {(s.task, s.name): _train_flags(s.argv) for s in evals if "--action-noise" in s.argv}
    for task in ("plug_insertion", "press_fit_assembly"):
        for sigma, rad in ((2.0, "0.002"), (5.0, "0.005"), (10.0, "0.01"), (20.0, "0.02")):
            f = noisy[(task, f"reference/scripted_noise_{sigma:g}mrad")]
            assert f["--policy"] == ["scripted"] and f["--action-noise"] == [rad]
    assert len(noisy) == 8
    assert budget.seeds() == list(range(budget.eval_seed, budget.eval_seed + budget.trials))
    # The held-out episodes are far from the evaluation seeds (demonstrations use data_seed + attempt).
    assert budget.eval_seed - budget.data_seed > 50 * budget.episodes


def test_cpu_budget_is_table_i_on_the_sim_preset_with_dart_data(tmp_path):
    """Issue 17's recipe: the `sim` preset (no checkpoint), >= 100 DART demonstrations per task, Stage 2 in
    the thousands of steps, 40 closed-loop episodes per method and task; only Table I's four methods."""
    budget = rp.get_budget("cpu")
    assert budget.preset == "sim" and budget.episodes >= 100 and budget.trials == 40
    assert budget.ablations and budget.ablation_tasks == ("plug_insertion",)  # Table II on one insertion task
    assert budget.steps_stage2 == 750 and budget.inject_noise == 0.005
    steps = rp.plan(budget, ["plug_insertion", "press_fit_assembly"], tmp_path, None)
    trains = [s for s in steps if s.name.endswith("/train")]
    assert sorted({s.name for s in trains if s.task == "press_fit_assembly"}) == [
        "forcevla/train", "forcevla2/train", "pi05/train", "psr_vla/train"]
    assert sorted({s.name for s in trains if s.task == "plug_insertion"}) == sorted(f"{r.name}/train" for r in rp.RUNS)
    assert len(trains) == 8 + 4 and all("--pi05" not in s.argv for s in steps)
    data = [_train_flags(s.argv) for s in steps if s.name == "data"]
    assert [f["--inject-noise"] for f in data] == [["0.005"], ["0.005"]]
    assert all(_train_flags(s.argv)["--preset"] == ["sim"] for s in steps if s.argv[0] == "train")
    # The paper's horizons p = k = 30 (1.0 s), in every training command (Stage 1 and every Stage 2).
    assert all({"psr.horizon=30", "pi05.action_horizon=30"} <= set(_train_flags(s.argv)["--set"])
               for s in steps if s.argv[0] == "train")
    evals = [s for s in steps if s.argv[:2] == ("sim", "eval")]
    assert len(evals) == 2 * (4 + 3 + len(rp.references()) + 4)
    assert all(_train_flags(s.argv)["--episodes"] == ["40"] for s in evals)


def test_paper_budget_plans_the_papers_schedule_and_stage2_steps_by_difficulty(tmp_path):
    """Sec. IV: 5k warmup to 2e-5, a cosine to 2e-6 over the next 50k steps (decay_steps 55k in openpi's
    convention) for every run whatever its length; Stage 1 10k steps; Stage 2 30k on hard and medium tasks,
    10k on easy ones; PaliGemma's tokenizer (--tokenizer) in every training run."""
    from psr_eval.sim.tasks import TASK_NAMES, get_task

    assert {t: get_task(t).difficulty for t in TASK_NAMES} == {
        "plug_insertion": "easy", "board_wiping": "easy", "press_fit_assembly": "medium"}
    budget = rp.get_budget("paper")
    tok = str(tmp_path / "paligemma_tokenizer.model")
    steps = rp.plan(budget, list(TASK_NAMES), tmp_path, "/ckpt/params", tokenizer=tok)
    trains = [s for s in steps if s.argv[:2] == ("train", "stage1") or s.name.endswith("/train")]
    assert len(trains) == 3 * (1 + len(rp.RUNS))
    want_stage2 = {"plug_insertion": "10000", "board_wiping": "10000", "press_fit_assembly": "30000"}
    for s in trains:
        f = _train_flags(s.argv)
        sets = dict(x.split("=", 1) for x in f["--set"])
        assert f["--steps"] == ["10000" if s.name == "stage1" else want_stage2[s.task]], s.command
        assert f["--preset"] == ["paper"] and f["--pi05"] == ["/ckpt/params"]
        assert {k: float(sets[k]) for k in ("optimizer.warmup_steps", "optimizer.peak_lr", "optimizer.decay_lr",
                                            "optimizer.decay_steps")} == {
            "optimizer.warmup_steps": 5000, "optimizer.peak_lr": 2e-5, "optimizer.decay_lr": 2e-6,
            "optimizer.decay_steps": 55000}, s.command
        assert f["--set"].count("optimizer.decay_steps=55000") == 1
        assert sets["data.tokenizer"] == tok
    # The small budgets still end each run's cosine at its own last step, and name no tokenizer.
    cpu = rp.plan(rp.get_budget("cpu"), ["board_wiping"], tmp_path, None)
    for s in cpu:
        if s.argv[0] == "train":
            f = _train_flags(s.argv)
            assert f"optimizer.decay_steps={f['--steps'][0]}" in f["--set"]
            assert not any(x.startswith("data.tokenizer=") for x in f["--set"])


def test_paper_budget_needs_a_tokenizer(tmp_path, capsys):
    assert psr(["reproduce", "--budget", "paper", "--tasks", "plug_insertion", "--out", str(tmp_path / "r"),
                "--pi05", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--tokenizer" in err[0] and "paligemma_tokenizer.model" in err[0], err
    assert not (tmp_path / "r").exists()


def test_unknown_budget_and_task_are_one_line_errors(tmp_path, capsys):
    assert psr(["reproduce", "--budget", "cpuu", "--tasks", "plug_insertion", "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "budget 'cpuu' not found" in err[0] and "'cpu'" in err[0]
    assert psr(["reproduce", "--budget", "smoke", "--tasks", "plug_inserton", "--out", str(tmp_path / "r"),
                "--compile-cache", "none"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "plug_inserton" in err[0]
    assert not (tmp_path / "r").exists()  # nothing written by a failed start


def test_budget_pin_refuses_another_budget_and_foreign_directories(tmp_path):
    out = tmp_path / "r"
    rp._pin(out, rp.get_budget("smoke"), None)
    rp._pin(out, rp.get_budget("smoke"), None)  # the same budget: a resume
    with pytest.raises(rp.ReproduceError, match=r"another budget \(differs in \[.*'steps_stage2'.*\]\)"):
        rp._pin(out, rp.get_budget("cpu"), None)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(rp.ReproduceError, match="not a reproduction directory"):
        rp._pin(foreign, rp.get_budget("smoke"), None)
    assert (foreign / "notes.txt").read_text() == "mine"
    # A directory pinned before steps_stage2_easy / decay_steps / inject_noise / ablations / ablation_tasks
    # existed resumes when its budget used their defaults.
    old = tmp_path / "old"
    rp._pin(old, rp.get_budget("smoke"), None)
    pinned = json.loads((old / rp.PINNED).read_text())
    for key in ("steps_stage2_easy", "decay_steps", "inject_noise", "ablations", "ablation_tasks"):
        del pinned["budget"][key]
    (old / rp.PINNED).write_text(json.dumps(pinned))
    rp._pin(old, rp.get_budget("smoke"), None)


def _blind(task: str, out: pathlib.Path, policy: str = "blind") -> tuple[str, ...]:
    return ("sim", "eval", "--task", task, "--policy", policy, "--episodes", "1", "--max-steps", "3",
            "--image-size", "32", "--out", str(out))


def test_interrupted_steps_resume_without_redoing_finished_ones(tmp_path):
    """Real psr commands: the second fails (a missing policy), the run stops there with a one-line error;
    the rerun skips the finished first step and runs the rest."""
    calls: list[list[str]] = []

    def counting(argv: list[str]) -> int:
        calls.append(argv)
        return psr(argv)

    first = rp.Step("plug_insertion", "reference/blind", _blind("plug_insertion", tmp_path / "a.json"))
    broken = rp.Step("plug_insertion", "x/closed_loop", _blind("plug_insertion", tmp_path / "b.json",
                                                               str(tmp_path / "no_policy")))
    with pytest.raises(rp.ReproduceError, match="step plug_insertion x/closed_loop failed .*rerun"):
        rp.run_steps([first, broken], tmp_path, psr=counting, log=lambda s: None)
    assert len(calls) == 2 and (tmp_path / "a.json").exists() and not (tmp_path / "b.json").exists()
    record = json.loads((tmp_path / "plug_insertion" / "steps" / "reference__blind.json").read_text())
    assert record["argv"] == list(first.argv) and record["wall_s"] > 0
    assert not (tmp_path / "plug_insertion" / "steps" / "x__closed_loop.json").exists()
    stamp = (tmp_path / "a.json").stat().st_mtime_ns

    fixed = rp.Step("plug_insertion", "x/closed_loop", _blind("plug_insertion", tmp_path / "b.json"))
    calls.clear()
    lines: list[str] = []
    counts = rp.run_steps([first, fixed], tmp_path, psr=counting, log=lines.append)
    assert counts == {"ran": 1, "skipped": 1}
    assert calls == [list(fixed.argv)]  # the finished step was not run again
    assert (tmp_path / "a.json").stat().st_mtime_ns == stamp
    assert "skipped" in lines[0] and (tmp_path / "b.json").exists()


def test_spread_says_when_every_method_fails():
    from psr_eval.offline import success_table

    table = success_table({"a": {"t": (0, 20)}, "b": {"t": (0, 20)}})
    s = rp.spread(table, ["t"])
    assert s["per_task"] == {"t": "all fail"} and not s["any_separated"]
    table = success_table({"a": {"t": (18, 20)}, "b": {"t": (2, 20)}, "c": {"t": (20, 20)}})
    s = rp.spread(table, ["t"])
    assert s["per_task"] == {"t": "spread"}
    # Wilson 95%: 18/20 -> [0.699, 0.972], 2/20 -> [0.028, 0.301]: separated; 18/20 vs 20/20 [0.839, 1]: not.
    assert {(p["a"], p["b"]): p["separated"] for p in s["pairs"]} == {("a", "b"): True, ("a", "c"): False,
                                                                       ("b", "c"): True}


@pytest.mark.slow
def test_smoke_reproduction_writes_every_table_and_resumes(tmp_path):
    """`psr reproduce --budget smoke --tasks plug_insertion --train-seeds 2`: interrupted after seed 1's pi05
    run (a KeyboardInterrupt in the middle), then the same command finishes without redoing a finished step;
    seed 1's runs were trained with their own seeds, and the touch knockouts ran."""
    out = tmp_path / "repro"
    budget = rp.get_budget("smoke")
    steps = rp.plan(budget, ["plug_insertion"], out.resolve(), None, train_seeds=2)
    stop_at = next(i for i, s in enumerate(steps) if s.name == "seed1/pi05/train") + 1
    seen: list[str] = []

    def interrupting(argv: list[str]) -> int:
        if len(seen) == stop_at:
            raise KeyboardInterrupt
        seen.append(" ".join(argv))
        return psr(argv)

    with pytest.raises(KeyboardInterrupt):
        rp.reproduce(budget, ["plug_insertion"], out, train_seeds=2, psr=interrupting, log=lambda s: None)
    assert len(seen) == stop_at
    assert not list(out.glob("*/steps/*.lock"))  # the interrupted step's lock is released

    assert psr(["reproduce", "--budget", "smoke", "--tasks", "plug_insertion", "--out", str(out),
                "--train-seeds", "2"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["this_invocation"]["skipped"] == stop_at
    assert results["this_invocation"]["ran"] == len(steps) - stop_at
    methods = ("pi05", "forcevla", "forcevla2", "psr_vla")
    assert set(results["runs"]["plug_insertion"]) == {r.name for r in rp.RUNS} | {f"seed1/{m}" for m in methods}
    for name, run in results["runs"]["plug_insertion"].items():
        spec = next(r for r in rp.RUNS if r.name == run["run"])
        assert run["method"] == spec.method and run["ablation"] == spec.ablation
        assert run["train_seed"] == (1 if name.startswith("seed1/") else 0)
        assert run["actions"]["count"] > 0 and run["num_params"]["total"] > 0
        if run["run"] in rp.TOUCH_METHODS:
            assert run["knockout_touch"]["knockout"] == ["effort", "ft"]
            assert run["knockout_touch"]["seeds"] == budget.seeds()
    for m in methods:  # each seed's runs drew their own initialisation and data order
        cfg0 = json.loads((out / "plug_insertion" / m / "config.json").read_text())
        cfg1 = json.loads((out / "plug_insertion" / "seed1" / m / "config.json").read_text())
        assert (cfg0["seed"], cfg0["data"]["seed"], cfg1["seed"], cfg1["data"]["seed"]) == (0, 0, 1, 1)
    assert set(results["table_i"]) == set(methods)
    cell = results["table_i"]["psr_vla"]["plug_insertion"]
    assert cell["trials"] == 2 * budget.trials and len(cell["wilson95"]) == 2
    assert results["table_i_per_seed"]["psr_vla"]["plug_insertion"]["trials"] == [budget.trials] * 2
    assert set(results["knockout_touch"]["table"]) == {"forcevla", "forcevla2", "psr_vla"}
    assert set(results["table_ii"]) == {"psr_vla", "no_stage1", "shared_z6", "reversed", "output_level"}
    assert set(results["stage1"]["plug_insertion"]) == {"ft", "effort", "displacement"}
    assert set(results["stage1_by_seed"]["plug_insertion"]) == {"0", "1"}
    assert results["seed_schedule"]["plug_insertion"] == budget.seeds() == [20_000, 20_001]
    report = (out / "report.md").read_text()
    for section in ("Table I", "Per training seed", "## Knockout", "## References", "Table II", "Stage 1",
                    "plug_insertion (seed 1)", "## Seeds"):
        assert section in report, section
    for png in ("success_rates.png", "ablations.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _fake_outputs(out: pathlib.Path, budget, task: str, wins: dict[str, int | list[int]], *, train_seeds: int = 1,
                  knocked: dict[str, list[int]] | None = None) -> None:
    """The files every finished step of `task` leaves (what collect reads), with chosen numbers: `wins[run]`
    successes (one per training seed, or one for all), `knocked[run]` those of its touch knockout."""
    def write(path: pathlib.Path, obj) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj))

    def trials(n_win: int, failure: str = "peak force 25.0 N > limit 20 N"):
        return {"success_rate": n_win / budget.trials, "wilson95": [0.0, 1.0],
                "trials": [{"seed": s, "success": i < n_win, "failure": None if i < n_win else failure}
                           for i, s in enumerate(budget.seeds())]}

    def per_seed(value, seed: int) -> int:
        return value[seed] if isinstance(value, list) else value

    root = out / task
    for seed in range(train_seeds):
        pre = root / rp.train_seed_prefix(seed)
        write(pre / "stage1_eval" / "stage1.json", {"targets": {t: {"mse": 1.0 + seed, "persistence_mse": 2.0,
                                                                    "relative_reduction": 0.5} for t in
                                                                ("ft", "effort", "displacement")}})
        for i, r in enumerate(budget.runs(task, seed)):
            run = pre / r.name
            write(run / "result.json", {"num_params": {"total": 10 + i}, "steps": budget.steps_stage2})
            # Arm channels 0-5 and 7-12 at 0.03 rad, grippers at 0.5 (they must not count): arm RMSE 30 mrad.
            rmse = [0.5 if c in (6, 13) else 0.03 for c in range(14)]
            write(run / "actions.json", {"mse": 0.2 + i / 100, "l1": 0.3, "count": 100, "episodes": 2, "windows": 5,
                                         "stride": 20, "seed": 0, "zero_action": {"mse": 0.45, "l1": 0.6, "count": 100},
                                         "raw": {"rmse": rmse, "count": 50}})
            if r.closed_loop:
                write(run / "closed_loop.json", trials(per_seed(wins.get(r.name, 0), seed)))
            if r.name in rp.TOUCH_METHODS:
                write(run / f"{rp.KNOCKOUT}.json", {**trials(per_seed((knocked or {}).get(r.name, 0), seed)),
                                                    "knockout": ["effort", "ft"]})
    for ref in rp.references():
        n = {"scripted": budget.trials, "blind": budget.trials // 2}.get(ref, 0)
        write(root / "reference" / f"{ref}.json", trials(n, "timeout"))
    for sigma, n in zip(budget.action_noise_mrad, (20, 18, 3, 0), strict=True):
        write(root / "reference" / f"{rp.noise_reference(sigma)}.json", trials(n))


def test_collect_and_report_carry_the_error_budget_and_arm_rmse(tmp_path):
    budget = dataclasses.replace(rp.get_budget("cpu"), trials=20, ablation_tasks=None)
    tasks = ["plug_insertion", "press_fit_assembly"]
    for task in tasks:
        _fake_outputs(tmp_path, budget, task, {"psr_vla": 2})
    steps = rp.plan(budget, tasks, tmp_path, None)
    results = rp.collect(budget, tasks, tmp_path, steps)
    eb = results["error_budget"]
    assert eb["sigma_mrad"] == [2.0, 5.0, 10.0, 20.0]
    assert [eb["table"][k]["overall"]["successes"] for k in ("2 mrad", "5 mrad", "10 mrad", "20 mrad")] == [40, 36, 6, 0]
    assert eb["table"]["5 mrad"]["plug_insertion"]["trials"] == 20
    for task in tasks:
        for run in results["runs"][task].values():
            assert run["arm_rmse_rad"] == pytest.approx(0.03)  # the grippers' 0.5 is left out
    assert results["table_i"]["psr_vla"]["overall"]["successes"] == 4
    assert results["runs"]["plug_insertion"]["psr_vla"]["closed_loop"]["failures"] == {"force limit": 18}
    results["this_invocation"] = {"ran": 0, "skipped": len(steps), "wall_s": 0.0}
    rp.write_report(results, tmp_path)
    report = (tmp_path / "report.md").read_text()
    assert "## Error budget" in report and "| 5 mrad | 18/20 (90.0%" in report
    assert "plug_insertion psr_vla 30 mrad" in report and "arm RMSE (mrad)" in report
    assert results["references"]["by_task"]["plug_insertion"]["hold"]["successes"] == 0
    assert "## Table II" in report and results["table_ii"]


def test_collect_and_report_without_ablations_say_table_ii_was_not_run(tmp_path):
    """A budget without ablations trains Table I's methods only: results and report hold no ablation rows and
    say why."""
    budget = dataclasses.replace(rp.get_budget("cpu"), ablations=False)
    _fake_outputs(tmp_path, budget, "plug_insertion", {"psr_vla": 30, "pi05": 12})
    steps = rp.plan(budget, ["plug_insertion"], tmp_path, None)
    results = rp.collect(budget, ["plug_insertion"], tmp_path, steps)
    assert set(results["runs"]["plug_insertion"]) == {"pi05", "forcevla", "forcevla2", "psr_vla"}
    assert results["table_ii"] == {} and results["ablations"] == []
    assert results["table_i"]["psr_vla"]["plug_insertion"]["successes"] == 30
    assert results["table_i"]["psr_vla"]["plug_insertion"]["trials"] == 40
    results["this_invocation"] = {"ran": 0, "skipped": len(steps), "wall_s": 0.0}
    figs = rp.write_report(results, tmp_path)
    assert [p.name for p in figs] == ["success_rates.png"]
    assert "Not run at this budget" in (tmp_path / "report.md").read_text()


def test_failure_counts_name_both_force_limits():
    trials = [{"success": False, "failure": "sustained force 10.2 N over 0.5 s > limit 10 N"},
              {"success": False, "failure": "peak force 31.0 N > limit 30 N"},
              {"success": False, "failure": "timeout"}, {"success": True, "failure": None}]
    assert rp._failure_counts(trials) == {"sustained force limit": 1, "force limit": 1, "timeout": 1}


def test_train_seeds_plan_gives_every_seed_its_own_runs_on_one_evaluation_schedule(tmp_path):
    """--train-seeds 3 on the cpu budget: seed 0 keeps the single-seed layout and commands; seeds 1, 2 train
    their own Stage 1 and Stage-2 runs under seed<k>/ with their own init, data order and pi0.5; every method,
    seed and reference is evaluated on seeds 50000 + i; the touch-using methods also with all touch knocked
    out; ablations on plug_insertion for seed 0 only; every step needs only earlier steps."""
    budget = rp.get_budget("cpu")
    tasks = ["plug_insertion", "board_wiping", "press_fit_assembly"]
    steps = rp.plan(budget, tasks, tmp_path, None, train_seeds=3)
    one = rp.plan(budget, tasks, tmp_path, None)
    by_name = {(s.task, s.name): s for s in steps}
    assert all(by_name[(s.task, s.name)] == s for s in one)  # seed 0: the single-seed plan, unchanged
    assert budget.eval_seed == 50_000 and budget.seeds()[:2] == [50_000, 50_001]
    n_refs = len(rp.references())
    # per task: data, 3 x (Stage 1 + its eval), 3 x 4 methods x (train, actions, closed loop), 3 x 3
    # knockouts, the references and the error budget; plug_insertion adds 4 ablations x (train, actions).
    assert len(steps) == 3 * (1 + 3 * 2 + 3 * 4 * 3 + 3 * 3 + n_refs + 4) + 4 * 2
    for task in tasks:
        for seed in (1, 2):
            s1 = by_name[(task, f"seed{seed}/stage1")]
            f = _train_flags(s1.argv)
            assert f["--out"] == [str(tmp_path / task / f"seed{seed}" / "stage1")]
            assert {f"seed={seed}", f"data.seed={seed}", f"pi05_seed={seed}"} <= set(f["--set"])
            for m in ("pi05", "forcevla", "forcevla2", "psr_vla"):
                f = _train_flags(by_name[(task, f"seed{seed}/{m}/train")].argv)
                assert f["--out"] == [str(tmp_path / task / f"seed{seed}" / m)]
                assert {f"seed={seed}", f"data.seed={seed}", f"pi05_seed={seed}"} <= set(f["--set"])
                assert f["--init"] == ([str(tmp_path / task / f"seed{seed}" / "stage1")] if m == "psr_vla" else ["none"])
                assert (task, f"seed{seed}/{m}/closed_loop") in by_name
            assert (task, f"seed{seed}/no_stage1/train") not in by_name
        assert not any(x.startswith(("seed=", "data.seed=", "pi05_seed=")) for x in _train_flags(
            by_name[(task, "psr_vla/train")].argv)["--set"])
    assert {s.task for s in steps if s.name == "no_stage1/train"} == {"plug_insertion"}
    knock = [s for s in steps if s.name.endswith("/knockout_touch")]
    assert len(knock) == 3 * 3 * 3 and {s.name.rsplit("/", 2)[-2] for s in knock} == {"forcevla", "forcevla2", "psr_vla"}
    for s in knock:
        f = _train_flags(s.argv)
        assert f["--knockout"] == ["effort,ft"] and f["--seed"] == ["50000"] and f["--episodes"] == ["40"]
        assert f["--policy"] == [f["--out"][0].replace("knockout_touch.json", "policy")]
    for s in steps:
        if s.argv[:2] == ("sim", "eval"):
            assert _train_flags(s.argv)["--seed"] == ["50000"]
    seen: set[tuple[str, str]] = set()
    for s in steps:
        assert all((s.task, n) in seen for n in s.needs), s.name
        seen.add((s.task, s.name))
    assert by_name[("plug_insertion", "seed2/psr_vla/train")].needs == ("data", "seed2/stage1")
    # With a checkpoint the pi0.5 is read, not drawn: no pi05_seed.
    paper = rp.plan(rp.get_budget("paper"), ["plug_insertion"], tmp_path, "/ckpt", train_seeds=2)
    f = _train_flags(next(s for s in paper if s.name == "seed1/pi05/train").argv)
    assert {"seed=1", "data.seed=1"} <= set(f["--set"]) and not any(x.startswith("pi05_seed=") for x in f["--set"])
    with pytest.raises(rp.ConfigError, match="--train-seeds must be >= 1"):
        rp.plan(budget, tasks, tmp_path, None, train_seeds=0)


def test_references_follow_the_scripted_policy_kinds():
    from psr_eval.sim.experts import POLICY_KINDS

    assert rp.references() == tuple(POLICY_KINDS)
    assert {"scripted", "blind", "hold"} <= set(rp.references())


def test_smoke_budget_never_touches_the_evaluation_schedule():
    """The smoke budget (tests, CI) runs its episodes on design seeds; cpu and paper on 50000 + i."""
    assert rp.get_budget("smoke").eval_seed == rp.DESIGN_SEED == 20_000
    assert rp.get_budget("cpu").eval_seed == rp.get_budget("paper").eval_seed == 50_000


def test_collect_pools_training_seeds_and_reports_knockout_comparisons_and_seed_ranges(tmp_path):
    budget = rp.get_budget("cpu")
    tasks = ["plug_insertion", "press_fit_assembly"]
    wins = {"pi05": [10, 12, 14], "forcevla": [20, 20, 20], "forcevla2": [30, 31, 29], "psr_vla": [38, 36, 40]}
    knocked = {"forcevla": [20, 18, 19], "forcevla2": [10, 11, 9], "psr_vla": [8, 6, 10]}
    for task in tasks:
        _fake_outputs(tmp_path, budget, task, wins, train_seeds=3, knocked=knocked)
    steps = rp.plan(budget, tasks, tmp_path, None, train_seeds=3)
    results = rp.collect(budget, tasks, tmp_path, steps, train_seeds=3)
    assert results["train_seeds"] == [0, 1, 2]
    t1 = results["table_i"]
    assert t1["psr_vla"]["plug_insertion"]["successes"] == 114 and t1["psr_vla"]["plug_insertion"]["trials"] == 120
    assert t1["pi05"]["overall"]["successes"] == 72 and t1["pi05"]["overall"]["trials"] == 240
    assert results["table_i_per_seed"]["forcevla2"]["press_fit_assembly"] == {"successes": [30, 31, 29],
                                                                               "trials": [40, 40, 40]}
    assert set(results["runs"]["plug_insertion"]) == {
        *(f"{p}{m}" for p in ("", "seed1/", "seed2/") for m in ("pi05", "forcevla", "forcevla2", "psr_vla")),
        "no_stage1", "shared_z6", "reversed", "output_level"}
    assert results["runs"]["plug_insertion"]["seed2/psr_vla"]["train_seed"] == 2
    assert set(results["runs"]["press_fit_assembly"]) == {
        f"{p}{m}" for p in ("", "seed1/", "seed2/") for m in ("pi05", "forcevla", "forcevla2", "psr_vla")}
    # Knockout: pooled over seeds, drop in points (psr_vla 114/120 -> 24/120: 75 points).
    ko = results["knockout_touch"]
    assert ko["streams"] == ["effort", "ft"] and set(ko["table"]) == {"forcevla", "forcevla2", "psr_vla"}
    assert ko["table"]["psr_vla"]["plug_insertion"]["successes"] == 24
    assert ko["drop_points"]["psr_vla"]["plug_insertion"] == pytest.approx(75.0)
    assert ko["drop_points"]["forcevla"]["overall"] == pytest.approx(100 * (120 - 114) / 240)
    assert results["runs"]["plug_insertion"]["forcevla"]["knockout_touch"]["knockout"] == ["effort", "ft"]
    # Comparisons: 114/120 vs 36/120 separate; forcevla2 90/120 vs forcevla 60/120 too; psr_vla ahead of pi05.
    comp = results["comparisons"]
    sep = {(p["a"], p["b"]): p["separated"] for p in comp["pairs"]["plug_insertion"]}
    assert sep[("pi05", "psr_vla")] and sep[("forcevla", "forcevla2")] and sep[("forcevla2", "psr_vla")]
    assert comp["psr_vla_vs_pi05"]["overall"] == {"psr_vla": 228 / 240, "pi05": 72 / 240, "ahead": True,
                                                  "separated": True}
    assert results["table_ii"] and set(results["table_ii"]["psr_vla"]) == {"plug_insertion"}
    assert results["ablation_tasks"] == ["plug_insertion"]
    assert results["stage1_by_seed"]["press_fit_assembly"]["2"]["ft"]["mse"] == 3.0
    assert results["stage1"]["press_fit_assembly"]["ft"]["mse"] == 1.0
    ranges = {r["seeds"]: r["used_for"] for r in results["seed_ranges"]}
    assert {"50000..50039", "20000+i", "10000+i", "30000+i", "1000+i", "0+attempt", "0..2", "held-out split"} == set(ranges)
    assert "evaluation" in ranges["50000..50039"] and "design" in ranges["20000+i"]

    results["this_invocation"] = {"ran": 0, "skipped": len(steps), "wall_s": 0.0}
    rp.write_report(results, tmp_path)
    report = (tmp_path / "report.md").read_text()
    assert "| psr_vla | 38, 36, 40 of 40 | 38, 36, 40 of 40 |" in report
    assert "## Knockout" in report and "| psr_vla | plug_insertion | 114/120 (95.0%" in report and "| +75.0 |" in report
    assert "PSR-VLA vs pi05, overall: PSR-VLA 95.0% vs 30.0%: ahead of pi05 (intervals separate)" in report
    assert "| 50000..50039 |" in report and "| 20000+i |" in report
    assert "press_fit_assembly (seed 2)" in report and "Training seeds 0..2" in report
    assert "for training seed 0 only" in report


def test_two_processes_share_one_plan_each_step_once_after_its_needs(tmp_path):
    """Two run_steps on one DIR at once (threads here, processes in use): every step runs exactly once, never
    before the steps it needs have their records, and both return when the whole plan is finished."""
    import threading
    import time as _time

    def step(name: str, needs: tuple[str, ...] = ()) -> rp.Step:
        return rp.Step("t", name, ("fake", name), needs)

    steps = [step("data"), step("stage1", ("data",)), step("a/train", ("data",)), step("b/train", ("data",)),
             step("c/train", ("data", "stage1")), step("a/eval", ("a/train",)), step("reference/x")]
    ran: list[tuple[str, str]] = []
    violations: list[str] = []
    lock = threading.Lock()

    def fake(argv: list[str]) -> int:
        me = next(s for s in steps if s.argv[1] == argv[1])
        for n in me.needs:
            if not rp._record_path(tmp_path, next(s for s in steps if s.name == n)).exists():
                violations.append(f"{me.name} before {n}")
        with lock:
            ran.append((threading.current_thread().name, me.name))
        _time.sleep(0.05)
        return 0

    counts: dict[str, dict[str, int]] = {}

    def worker(name: str) -> None:
        counts[name] = rp.run_steps(steps, tmp_path, psr=fake, log=lambda s: None, poll_s=0.01)

    threads = [threading.Thread(target=worker, args=(n,), name=n) for n in ("p1", "p2")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not violations
    assert sorted(n for _, n in ran) == sorted(s.name for s in steps)  # each exactly once
    assert {who for who, _ in ran} == {"p1", "p2"}  # the work was shared
    assert counts["p1"]["ran"] + counts["p2"]["ran"] == len(steps)
    assert all(c["ran"] + c["skipped"] == len(steps) for c in counts.values())
    assert not list((tmp_path / "t" / "steps").glob("*.lock"))


def test_a_killed_process_lock_is_taken_over(tmp_path):
    import subprocess
    import sys

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    s = rp.Step("t", "x/train", ("fake",))
    lock = rp._record_path(tmp_path, s).with_suffix(".lock")
    lock.parent.mkdir(parents=True)
    import socket

    lock.write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    assert rp.run_steps([s], tmp_path, psr=lambda argv: 0, log=lambda m: None) == {"ran": 1, "skipped": 0}
    assert not lock.exists() and rp._finished(tmp_path, s) is not None
    # An empty lock (a process killed between creating and writing it) is stale once it is a minute old.
    import os

    s2 = rp.Step("t", "y/train", ("fake2",))
    lock2 = rp._record_path(tmp_path, s2).with_suffix(".lock")
    lock2.write_text("")
    assert rp._try_lock(lock2) == {"pid": None, "host": None}  # fresh: someone is writing it
    os.utime(lock2, (lock2.stat().st_atime - 120, lock2.stat().st_mtime - 120))
    assert rp.run_steps([s2], tmp_path, psr=lambda argv: 0, log=lambda m: None) == {"ran": 1, "skipped": 0}
    assert not lock2.exists()


def test_cpu_budget_over_three_tasks_and_three_training_seeds_fits_six_hours_on_two_processes(tmp_path):
    """The estimate from the last cpu reproduction's measured step times (docs/reproduce_cpu_sim: the same
    preset, data and closed loop; two processes on the 2 cores): each planned step at the mean measured wall
    of its kind, training scaled by its steps; shared by two processes on one DIR."""
    measured = json.loads((pathlib.Path(__file__).parents[1] / "docs" / "reproduce_cpu_sim" / "results.json").read_text())
    budget = rp.get_budget("cpu")
    steps = rp.plan(budget, ["plug_insertion", "board_wiping", "press_fit_assembly"], tmp_path, None, train_seeds=3)
    est = rp.estimate_wall(steps, budget, measured, processes=2)
    assert est["steps"] == len(steps)
    # 40 Stage-2 runs of 750 steps at the measured mean: 8 runs of 1000 steps took 6259.0 s (0.78 s a step).
    assert est["by_kind_s"]["train"] == pytest.approx(40 * 750 * 6258.95 / 8000, rel=1e-5)
    assert est["wall_s"] <= 6 * 3600
