"""The phases of `psr train` (psr_train.run.train) one at a time: what RUN_DIR's state means, where the
tokenizer comes from, the start checks (nothing written), and the restore-or-initialize choice of the
parameters and of the training state. The end-to-end runs are tests/test_train.py's; these use its small
setup (a 4-episode sim dataset, the small pi0.5 checkpoint, a tokenizer) but never take a step."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from psr_train import config as cfg_lib
from psr_train import run as run_lib
from psr_train.checkpoints import RunCheckpoints
from psr_train.run import RunPaths, TrainError
from psr_train.run_files import CHECKPOINTS, CONFIG, NORM_STATS, TOKENIZER


@pytest.fixture(scope="module")
def setup(small_training):
    """test_train.py's small setup (conftest's, made once per session: these tests only read it)."""
    return small_training


def _config(setup, stage: str = "stage1", *sets: str) -> cfg_lib.TrainConfig:
    config = cfg_lib.apply_overrides(cfg_lib.preset("sim_tiny", stage), [*setup["sets"], *sets])
    return config.replace(steps=4, save_every=2)


def _paths(setup, out: pathlib.Path, init: pathlib.Path | None = None) -> RunPaths:
    return RunPaths(data=setup["data"], pi05=setup["pi05"], out=out, init=init)


def _listing(d: pathlib.Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*")) if d.exists() else []


def test_run_state_names_every_kind_of_run_directory(tmp_path):
    out = tmp_path / "run"
    assert run_lib.run_state(out, fresh=False) == "new" and run_lib.run_state(out, fresh=True) == "new"
    out.mkdir()
    assert run_lib.run_state(out, fresh=False) == "restart"  # killed before it wrote anything
    (out / "notes.txt").write_text("mine")
    with pytest.raises(TrainError, match=r"not a run directory \(holds \['notes.txt'\]\)"):
        run_lib.run_state(out, fresh=False)
    assert run_lib.run_state(out, fresh=True) == "fresh"
    (out / CONFIG).write_text("{}")
    assert run_lib.run_state(out, fresh=False) == "restart"  # config.json, no checkpoint yet: from step 0
    (out / CHECKPOINTS / "tmp_in_flight").mkdir(parents=True)  # not a complete checkpoint
    assert run_lib.run_state(out, fresh=False) == "restart"
    (out / CHECKPOINTS / "4").mkdir()
    assert run_lib.run_state(out, fresh=False) == "resume" and run_lib.run_state(out, fresh=True) == "fresh"
    (tmp_path / "a_file").write_text("")
    with pytest.raises(TrainError, match="exists and is not a directory"):
        run_lib.run_state(tmp_path / "a_file", fresh=True)


def test_tokenizer_source_is_the_given_then_the_resumed_runs_then_the_init_runs(tmp_path):
    out, init = tmp_path / "out", tmp_path / "stage1"
    for d in (out, init):
        d.mkdir()
        (d / TOKENIZER).write_bytes(b"spm")
    config = cfg_lib.preset("sim_tiny", "stage2")
    assert config.data.tokenizer is None
    paths = RunPaths(data=tmp_path, pi05=None, out=out, init=init)
    assert run_lib.tokenizer_source(config, paths, out, "resume") == out / TOKENIZER
    assert run_lib.tokenizer_source(config, paths, out, "restart") == init / TOKENIZER  # a restart reuses no file of its own
    no_init = RunPaths(data=tmp_path, pi05=None, out=out)
    assert run_lib.tokenizer_source(config, no_init, out, "resume") == out / TOKENIZER
    assert run_lib.tokenizer_source(config, no_init, out, "new") is None  # trained on the prompts
    (out / TOKENIZER).unlink()
    assert run_lib.tokenizer_source(config, no_init, out, "resume") is None
    given = cfg_lib.apply_overrides(config, [f"data.tokenizer={tmp_path / 'given.model'}"])
    with pytest.raises(TrainError, match=r"data.tokenizer .*given.model: no such file"):
        run_lib.tokenizer_source(given, paths, out, "resume")
    (tmp_path / "given.model").write_bytes(b"spm")
    assert run_lib.tokenizer_source(given, paths, out, "resume") == tmp_path / "given.model"


def test_resolve_run_checks_everything_and_writes_nothing(setup, tmp_path):
    config = _config(setup)
    out = tmp_path / "run"
    run = run_lib.resolve_run(config, _paths(setup, out), fresh=False)
    assert (run.mode, run.resume_step, run.out) == ("new", None, out.resolve())
    assert run.pi05_from.kind == "checkpoint" and run.pi05_from.path == setup["pi05"]
    assert run.config == cfg_lib.resolve_data(config, run.dataset) and list(run.dataset.tasks) == ["plug_insertion"]
    assert not out.exists()

    out.mkdir()
    (out / CONFIG).write_text(json.dumps(run.config.to_dict()))
    (out / CHECKPOINTS / "2").mkdir(parents=True)
    (out / CHECKPOINTS / "3").mkdir()
    before = _listing(out)
    resumed = run_lib.resolve_run(config, _paths(setup, out), fresh=False)
    assert (resumed.mode, resumed.resume_step) == ("resume", 3)  # the latest checkpoint
    assert run_lib.resolve_run(config, _paths(setup, out), fresh=True).mode == "fresh"
    other = _config(setup, "stage1", "optimizer.peak_lr=0.5")
    with pytest.raises(TrainError, match=r"config differs from the run's .*optimizer.peak_lr"):
        run_lib.resolve_run(other, _paths(setup, out), fresh=False)
    assert run_lib.resolve_run(other, _paths(setup, out), fresh=True).config.optimizer.peak_lr == 0.5
    baseline = _config(setup, "stage2").replace(method="forcevla")
    with pytest.raises(TrainError, match="method 'forcevla' has no PSR encoder"):
        run_lib.resolve_run(baseline, _paths(setup, tmp_path / "b", init=out), fresh=False)
    with pytest.raises(TrainError, match=r"not a finished Stage-1 run \(.*psr_params is missing\)"):
        run_lib.resolve_run(_config(setup, "stage2"), _paths(setup, tmp_path / "c", init=out), fresh=False)
    assert _listing(out) == before and not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_params_and_state_are_initialized_for_a_new_run_and_restored_for_a_resumed_one(setup, tmp_path):
    """A new run loads pi0.5 and initializes the rest, then a fresh state (step 0, Adam's moments 0); the
    resumed run gets shapes only for what its checkpoint holds and restores the state and the loader's
    position; a checkpoint of another config, or one holding another step, is a one-line error."""
    log: list[str] = []
    out = tmp_path / "run"
    config = _config(setup)
    run = run_lib.resolve_run(config, _paths(setup, out), fresh=False)
    mesh = run_lib.build_mesh(run.config)
    normalizer = run_lib._dataset_normalizer(run.dataset)
    tokenizer = run_lib.write_run_dir(run, normalizer, main=True, log=log.append)
    assert {CONFIG, TOKENIZER, NORM_STATS} <= set(_listing(out))
    assert (out / TOKENIZER).read_bytes() == pathlib.Path(config.data.tokenizer).read_bytes()

    k_init, k_run = jax.random.split(jax.random.key(0))
    model, num_params, trainable, frozen = run_lib.initial_params(run, mesh, k_init, log.append)
    assert set(trainable) == {"psr_encoder", "psr_decoder"}  # Stage 1: pi0.5 and the injections frozen
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves((trainable, frozen)))
    assert num_params["total"] == sum(n for g, n in num_params.items() if g != "total")
    assert f"pi0.5 from {setup['pi05']}" in log
    layout = run_lib.state_layout(run.config, trainable, frozen, mesh, k_run)
    data = run_lib.build_data(run, mesh, normalizer, tokenizer)
    ckpts = RunCheckpoints(out, save_every=2, keep=5)
    try:
        state = run_lib.restore_or_init(run, ckpts, layout, trainable, data.loader, log.append)
        assert int(state.step) == 0 and state.ema is None
        jax.tree.map(np.testing.assert_array_equal, state.trainable, trainable)
        assert not any(np.any(np.asarray(x)) for x in jax.tree.leaves(state.opt_state))  # Adam's moments, count
        next(data.loader), next(data.loader)
        moved = state.replace(step=jnp.int32(2), trainable=jax.tree.map(lambda x: x + 1, state.trainable))
        other = json.loads(json.dumps(run.config.to_dict()))
        other["optimizer"]["peak_lr"] = 0.5
        ckpts.save(2, moved, data.loader.state(), run.config.to_dict())
        ckpts.save(3, moved.replace(step=jnp.int32(3)), data.loader.state(), other)  # another config
        ckpts.save(4, moved, data.loader.state(), run.config.to_dict())  # holds step 2
        ckpts.wait()
        loader_state = data.loader.state()
    finally:
        data.loader.close()
        ckpts.close()

    resumed = run_lib.resolve_run(config, _paths(setup, out), fresh=False)  # a new run on RUN_DIR
    assert (resumed.mode, resumed.resume_step) == ("resume", 4)  # the latest checkpoint
    log.clear()
    _, _, target, frozen_again = run_lib.initial_params(resumed, mesh, k_init, log.append)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(target))  # the restore target
    jax.tree.map(np.testing.assert_array_equal, frozen_again, frozen)  # Stage 1 reads its frozen pi0.5 again
    assert f"pi0.5 from {setup['pi05']}" in log
    loader = run_lib.build_data(resumed, mesh, normalizer, tokenizer).loader

    def restore(step: int):  # as a resumed run does: a checkpoint manager of its own, one restore
        ckpts = RunCheckpoints(out, save_every=2, keep=5)
        try:
            return run_lib.restore_or_init(dataclasses.replace(resumed, resume_step=step), ckpts, layout, target,
                                           loader, log.append)
        finally:
            ckpts.close()

    try:
        restored = restore(2)
        assert int(restored.step) == 2 and loader.state() == loader_state
        jax.tree.map(np.testing.assert_array_equal, restored.trainable, moved.trainable)
        jax.tree.map(np.testing.assert_array_equal, restored.opt_state, moved.opt_state)
        assert any(line.startswith(f"resumed from {out.resolve() / CHECKPOINTS / '2'} (step 2, loader epoch")
                   for line in log), log
        with pytest.raises(TrainError, match=r"checkpoint .*3: config differs: optimizer.peak_lr"):
            restore(3)
        with pytest.raises(TrainError, match=r"checkpoint .*4 holds step 2"):
            restore(4)
    finally:
        loader.close()


def test_stage2_resume_reads_no_pi05_and_a_new_stage2_run_starts_from_stage1s_encoder(setup, tmp_path):
    """Stage 2 trains all of pi0.5: resuming, its parameters are shapes only (the base checkpoint is not
    read); a new run with --init takes Stage 1's trained encoder and fresh injections."""
    from openpi_bridge.checkpoint import save_params

    log: list[str] = []
    stage1 = tmp_path / "stage1"
    s1 = run_lib.resolve_run(_config(setup), _paths(setup, stage1), fresh=False)
    mesh = run_lib.build_mesh(s1.config)
    model, _, s1_trainable, _ = run_lib.initial_params(s1, mesh, jax.random.key(5), log.append)
    encoder = jax.tree.map(lambda x: x + 0.5, s1_trainable["psr_encoder"])
    save_params(stage1 / "psr_params", {"psr_encoder": encoder, "psr_decoder": s1_trainable["psr_decoder"]})

    out = tmp_path / "run"
    config = _config(setup, "stage2")
    new = run_lib.resolve_run(config, _paths(setup, out, init=stage1), fresh=False)
    _, num_params, trainable, frozen = run_lib.initial_params(new, mesh, jax.random.key(5), log.append)
    assert "psr_decoder" not in trainable and "psr_decoder" not in num_params  # never loaded in Stage 2
    assert frozen == {} and {"psr_encoder", "psr_injection", "PaliGemma"} <= set(trainable)
    jax.tree.map(np.testing.assert_array_equal, trainable["psr_encoder"], encoder)
    fresh = jax.jit(lambda k: run_lib._init_method_leaves(model, k, {"psr_injection": None}))(jax.random.key(5))
    jax.tree.map(np.testing.assert_array_equal, trainable["psr_injection"], fresh["psr_injection"])

    log.clear()
    resumed = dataclasses.replace(new, mode="resume", resume_step=2)
    _, _, target, frozen = run_lib.initial_params(resumed, mesh, jax.random.key(5), log.append)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(target)) and frozen == {}
    assert not any(line.startswith("pi0.5 from") for line in log)
