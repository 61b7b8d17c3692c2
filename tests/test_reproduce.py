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
    budget = dataclasses.replace(rp.get_budget("cpu"), ablations=True)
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
    assert len(evals) == 2 * (4 + 3 + 4)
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
    assert budget.preset == "sim" and budget.episodes >= 100 and budget.trials == 40 and not budget.ablations
    assert budget.steps_stage2 >= 1000 and budget.inject_noise == 0.005
    steps = rp.plan(budget, ["plug_insertion", "press_fit_assembly"], tmp_path, None)
    trains = [s for s in steps if s.name.endswith("/train")]
    assert sorted({s.name for s in trains}) == ["forcevla/train", "forcevla2/train", "pi05/train", "psr_vla/train"]
    assert len(trains) == 8 and all("--pi05" not in s.argv for s in steps)
    data = [_train_flags(s.argv) for s in steps if s.name == "data"]
    assert [f["--inject-noise"] for f in data] == [["0.005"], ["0.005"]]
    assert all(_train_flags(s.argv)["--preset"] == ["sim"] for s in steps if s.argv[0] == "train")
    # The paper's horizons p = k = 30 (1.0 s), in every training command (Stage 1 and every Stage 2).
    assert all({"psr.horizon=30", "pi05.action_horizon=30"} <= set(_train_flags(s.argv)["--set"])
               for s in steps if s.argv[0] == "train")
    evals = [s for s in steps if s.argv[:2] == ("sim", "eval")]
    assert len(evals) == 2 * (4 + 3 + 4) and all(_train_flags(s.argv)["--episodes"] == ["40"] for s in evals)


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
    # A directory pinned before steps_stage2_easy / decay_steps / inject_noise / ablations existed resumes
    # when its budget used their defaults.
    old = tmp_path / "old"
    rp._pin(old, rp.get_budget("smoke"), None)
    pinned = json.loads((old / rp.PINNED).read_text())
    for key in ("steps_stage2_easy", "decay_steps", "inject_noise", "ablations"):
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
    """`psr reproduce --budget smoke --tasks plug_insertion`: interrupted after the Stage-2 run of psr_vla
    (a KeyboardInterrupt in the middle), then the same command finishes without redoing a finished step."""
    out = tmp_path / "repro"
    budget = rp.get_budget("smoke")
    steps = rp.plan(budget, ["plug_insertion"], out.resolve(), None)
    stop_at = next(i for i, s in enumerate(steps) if s.name == "psr_vla/train") + 1
    seen: list[str] = []

    def interrupting(argv: list[str]) -> int:
        if len(seen) == stop_at:
            raise KeyboardInterrupt
        seen.append(" ".join(argv))
        return psr(argv)

    with pytest.raises(KeyboardInterrupt):
        rp.reproduce(budget, ["plug_insertion"], out, psr=interrupting, log=lambda s: None)
    assert len(seen) == stop_at

    assert psr(["reproduce", "--budget", "smoke", "--tasks", "plug_insertion", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["this_invocation"]["skipped"] == stop_at
    assert results["this_invocation"]["ran"] == len(steps) - stop_at
    assert set(results["runs"]["plug_insertion"]) == {r.name for r in rp.RUNS}
    for name, run in results["runs"]["plug_insertion"].items():
        spec = next(r for r in rp.RUNS if r.name == name)
        assert run["method"] == spec.method and run["ablation"] == spec.ablation
        assert run["actions"]["count"] > 0 and run["num_params"]["total"] > 0
    assert set(results["table_i"]) == {"pi05", "forcevla", "forcevla2", "psr_vla"}
    cell = results["table_i"]["psr_vla"]["plug_insertion"]
    assert cell["trials"] == budget.trials and len(cell["wilson95"]) == 2
    assert set(results["table_ii"]) == {"psr_vla", "no_stage1", "shared_z6", "reversed", "output_level"}
    assert set(results["stage1"]["plug_insertion"]) == {"ft", "effort", "displacement"}
    assert results["seed_schedule"]["plug_insertion"] == budget.seeds()
    report = (out / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "Stage 1" in report
    for png in ("success_rates.png", "ablations.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _fake_outputs(out: pathlib.Path, budget, task: str, wins: dict[str, int]) -> None:
    """The files every finished step of `task` leaves (what collect reads), with chosen numbers."""
    def write(path: pathlib.Path, obj) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj))

    def trials(n_win: int, failure: str = "peak force 25.0 N > limit 20 N"):
        return {"success_rate": n_win / budget.trials, "wilson95": [0.0, 1.0],
                "trials": [{"seed": s, "success": i < n_win, "failure": None if i < n_win else failure}
                           for i, s in enumerate(budget.seeds())]}

    root = out / task
    write(root / "stage1_eval" / "stage1.json", {"targets": {t: {"mse": 1.0, "persistence_mse": 2.0,
                                                                 "relative_reduction": 0.5} for t in
                                                             ("ft", "effort", "displacement")}})
    for i, r in enumerate(budget.runs()):
        run = root / r.name
        write(run / "result.json", {"num_params": {"total": 10 + i}, "steps": budget.steps_stage2})
        # Arm channels 0-5 and 7-12 at 0.03 rad, grippers at 0.5 (they must not count): arm RMSE 30 mrad.
        rmse = [0.5 if c in (6, 13) else 0.03 for c in range(14)]
        write(run / "actions.json", {"mse": 0.2 + i / 100, "l1": 0.3, "count": 100, "episodes": 2, "windows": 5,
                                     "stride": 20, "seed": 0, "zero_action": {"mse": 0.45, "l1": 0.6, "count": 100},
                                     "raw": {"rmse": rmse, "count": 50}})
        if r.closed_loop:
            write(run / "closed_loop.json", trials(wins.get(r.name, 0)))
    for ref, n in (("scripted", budget.trials), ("blind", budget.trials // 2), ("hold", 0)):
        write(root / "reference" / f"{ref}.json", trials(n, "timeout"))
    for sigma, n in zip(budget.action_noise_mrad, (20, 18, 3, 0), strict=True):
        write(root / "reference" / f"{rp.noise_reference(sigma)}.json", trials(n))


def test_collect_and_report_carry_the_error_budget_and_arm_rmse(tmp_path):
    budget = dataclasses.replace(rp.get_budget("cpu"), trials=20, ablations=True)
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
    """The cpu budget trains Table I's methods only: results and report hold no ablation rows and say why."""
    budget = rp.get_budget("cpu")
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
