"""psr_train.policy and `psr demo` (a composition of psr sim generate, psr train stage1/stage2, psr sim eval).

Fast tests: the policy on a small PSR-VLA against a real simulator episode (its live history, prompt and
images equal the training pipeline's window at the same step; actions are the model's sample
unnormalized; under the evaluator with a replan interval it sees every frame), the held-out action
metric against a hand computation, the demo's command lines and CLI wiring.
Slow: the whole `psr demo` (smoke preset) end to end.
"""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest
from conftest import FIXTURES
from psr_eval.programs import demo
from psr_train import prompts
from psr_train.policy import PSRPolicy, make_sample_fn

from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig
from openpi_bridge.norm_stats import compute_norm_stats, quantile_unnormalize
from openpi_bridge.tokenizer import PaligemmaTokenizer
from psr_jax.data.episode import Episode
from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
from psr_jax.data.windowing import WindowConfig, make_window
from psr_jax.model_inputs import model_inputs
from psr_jax.psr_vla import PSRVLA, tiny_config_for

TASK = "plug_insertion"
H = 3  # history frames of the small policy


# ------------------------------------------------------------------------------------------ policy


def _small_pi05(vocab: int) -> Pi05Config:
    """6 layers (one per PSR level), 28 px images (4 tokens per camera), action dim 16 (>= the robot's 14 joints), horizon 4."""
    return Pi05Config(
        paligemma=GemmaConfig(width=32, depth=6, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8),
        action_expert=GemmaConfig(width=16, depth=6, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=8),
        siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=(14, 14)),
        action_dim=16, action_horizon=4, max_token_len=48, vocab_size=vocab, dtype="float32",
        image_resolution=(28, 28),
    )


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A small PSR-VLA, one real expert episode (32 px), its norm stats, a run-time tokenizer, a policy."""
    from psr_eval.sim.generate import expert_episodes

    episode = Episode.from_dict(next(expert_episodes(TASK, episodes=1, seed=0, image_size=32)), name="ep0")
    fields = {"ft": episode.ft, "joint_state": episode.joint_state, "joint_effort": episode.joint_effort,
              "action": episode.action}
    normalizer = TaskNormalizer({TASK: {NORM_KEYS[f]: compute_norm_stats(x, key=f) for f, x in fields.items()}})
    normalizer = normalizer.with_displacement_stats([episode], 4)  # p = the small pi0.5's action horizon
    sentences = prompts.prompt_sentences([episode], normalizer)
    tok_path = prompts.train_tokenizer(sentences, tmp_path_factory.mktemp("tok") / "spm", 512)
    base = tiny_config_for(_small_pi05(vocab=512))
    model = PSRVLA(base.replace(psr=base.psr.replace(history=H, effort_channels=14)), remat=False)
    tokenizer = PaligemmaTokenizer(tok_path, max_len=48)
    assert max(len(tokenizer.encode(s, add_bos=True)) for s in sentences) <= 48
    params = jax.jit(model.init)(jax.random.key(0, impl="rbg"))
    window_config = WindowConfig.from_psr(model.config.psr, image_size=(28, 28))
    sample = make_sample_fn(model, num_steps=2)
    policy = PSRPolicy(model, params, normalizer=normalizer, task=TASK, tokenizer=tokenizer.tokenize,
                       window_config=window_config, sample_fn=sample, rng=jax.random.key(5, impl="rbg"))
    return dict(episode=episode, normalizer=normalizer, tokenizer=tokenizer, model=model, params=params,
                window_config=window_config, sample=sample, policy=policy)


def test_policy_input_equals_the_training_window(served):
    """Serving builds, frame by frame, exactly the window the loader cuts from the recorded episode."""
    ep, policy = served["episode"], served["policy"]
    policy.reset()
    for t in range(H + 3):
        batch = policy.model_batch(ep.observation_at(t))
        want = make_window(ep, t, served["normalizer"], served["window_config"],
                           tokenizer=served["tokenizer"].tokenize)
        for key in ("ft_history", "joint_state_history", "joint_effort_history", "history_mask", "joint_mask",
                    "state", "tokenized_prompt", "tokenized_prompt_mask"):
            np.testing.assert_allclose(batch[key][0], want[key], rtol=1e-6, atol=1e-6, err_msg=f"t={t} {key}")
        for cam in ep.images:
            np.testing.assert_array_equal(batch["images"][cam][0], want["images"][cam], err_msg=f"t={t} {cam}")
    assert batch["history_mask"][0].all() and not make_window(ep, 0, served["normalizer"],
                                                             served["window_config"])["history_mask"][:-1].any()
    assert policy.frames_seen == H + 3
    policy.reset()
    assert policy.frames_seen == H + 3 and len(policy._history.frames) == 0


def test_policy_actions_are_the_models_sample_unnormalized(served):
    ep, policy = served["episode"], served["policy"]
    policy.reset()
    policy.calls = 0
    obs = ep.observation_at(0)
    batch = policy.model_batch(obs)  # what infer will see (pushes frame 0)
    policy.reset()
    chunk = policy.infer(obs)["actions"]
    assert chunk.shape == (4, 14) and np.isfinite(chunk).all()
    o, s = model_inputs(batch)
    normalized = np.asarray(served["sample"](policy.params, jax.random.fold_in(jax.random.key(5, impl="rbg"), 0), o, s))
    assert normalized.shape == (1, 4, 16)
    want = quantile_unnormalize(normalized[0, :, :14], served["normalizer"].stats[TASK]["actions"], key="actions")
    np.testing.assert_allclose(chunk, want, rtol=1e-5, atol=1e-6)
    assert "psr_decoder" not in policy.params  # the served policy has no training-only decoder
    with pytest.raises(KeyError, match="'prompt'"):
        policy.infer({k: v for k, v in obs.items() if k != "prompt"})
    bad = {**obs, "ft": np.full(12, np.nan, np.float32)}
    with pytest.raises(ValueError, match=r"observation\['ft'\]: expected finite"):
        policy.infer(bad)


def test_policy_under_the_evaluator_sees_every_frame(served):
    from psr_eval.sim.env import SimConfig, SimEnv
    from psr_eval.sim.evaluate import evaluate

    policy = served["policy"]
    before = policy.frames_seen
    with SimEnv(TASK, SimConfig(image_size=32, max_steps=7)) as env:
        result = evaluate(env, policy, episodes=1, seed=3, replan_interval=3)
    n = result.trials[0].steps  # 7 unless the untrained policy broke the force limit earlier
    assert n >= 4 and result.trials[0].infer_calls == math.ceil(n / 3)  # a chunk at steps 0, 3, 6
    assert policy.frames_seen - before == n  # observations 0..n-1: at infer calls and through observe
    assert result.policy == "psr_vla"


def test_policy_rejects_a_mismatched_window_config(served):
    with pytest.raises(ValueError, match="window_config.history is 5, the model needs 3"):
        PSRPolicy(served["model"], served["params"], normalizer=served["normalizer"], task=TASK,
                  tokenizer=served["tokenizer"].tokenize, window_config=served["window_config"].replace(history=5))
    with pytest.raises(Exception, match="no norm stats for task 'board_wiping'"):
        PSRPolicy(served["model"], served["params"], normalizer=served["normalizer"], task="board_wiping",
                  tokenizer=served["tokenizer"].tokenize, window_config=served["window_config"])


# ------------------------------------------------------------------------------------------ demo pieces


def test_stage1_eval_persistence_predicts_the_normalized_zero_displacement(served):
    """The baseline's "zero displacement" is normalize(0) with the displacement stats, not a literal 0."""
    from psr_train import evaluation

    from psr_jax.data.loader import stack_windows

    ep, cfg = served["episode"], served["window_config"]
    windows = [make_window(ep, t, served["normalizer"], cfg, tokenizer=served["tokenizer"].tokenize) for t in (3, 20)]
    batch = stack_windows(windows)
    zero = served["normalizer"].displacement_zero(TASK, cfg.prediction_horizon)
    assert np.abs(zero).max() > 0.1  # quantile normalization does not map 0 to 0 here
    np.testing.assert_allclose(batch["displacement_zero"][:, :zero.shape[0]], np.broadcast_to(zero, (2, zero.shape[0])))
    stage1_eval = jax.jit(evaluation.make_stage1_eval(served["model"]))
    _, sse_persistence, count = jax.device_get(stage1_eval(served["params"], batch)["displacement"])
    mask = batch["displacement_mask"]
    want = np.sum(np.where(mask, batch["displacement"] - batch["displacement_zero"], 0.0) ** 2)
    assert count == mask.sum() > 0
    np.testing.assert_allclose(sse_persistence, want, rtol=1e-5)


def test_stage2_action_metric_by_hand():
    from psr_train import evaluation

    from psr_jax import heldout

    batch = {
        "actions": np.array([[[1.0, 2.0, 9.0], [3.0, 4.0, 9.0]]], np.float32),  # [B=1, k=2, A=3]; dim 2 padding
        "action_mask": np.array([[True, True, False]]),
        "action_pad_mask": np.array([[True, False]]),  # step 1 is past the episode end
    }
    pred = np.array([[[0.0, 4.0, 0.0], [0.0, 0.0, 0.0]]], np.float32)
    # valid: step 0, dims 0-1 -> errors -1, 2: SE 5, AE 3, count 2
    assert [float(x) for x in heldout.action_errors(pred, batch)] == [5.0, 3.0, 2.0]
    sums = {"model": (5.0, 3.0, 2.0), "zero_action": (5.0, 3.0, 2.0)}  # zero action: errors -1, -2
    assert [float(x) for x in heldout.action_errors(np.zeros_like(pred), batch)] == [5.0, 3.0, 2.0]
    row = evaluation.stage2_heldout(lambda p, r, b: sums, None, [batch, batch], jax.random.key(0))
    assert row == {"eval/action_mse": 2.5, "eval/action_l1": 1.5, "eval/zero_action_mse": 2.5,
                   "eval/zero_action_l1": 1.5, "eval/count": 4.0}


def test_demo_config_commands_and_cli_wiring(tmp_path):
    from psr_eval.programs import cli

    args = cli.build_parser().parse_args(["demo", "--out", "x", "--steps-stage1", "3", "--preset", "smoke",
                                          "--set1", "psr.width=64"])
    assert args.func is demo._run and args.steps_stage1 == 3 and args.steps_stage2 is None and args.out == "x"
    assert args.set1 == ["psr.width=64"]
    cfg = demo.demo_preset("smoke", steps_stage1=3)
    assert cfg.steps_stage1 == 3 and cfg.episodes == 4
    with pytest.raises(ValueError, match="Did you mean 'smoke'"):
        demo.demo_preset("smok")
    with pytest.raises(ValueError, match="need at least 1 held-out"):
        demo.DemoConfig(episodes=2, heldout_fraction=0.1)
    assert (FIXTURES / "openpi_pi05_tiny_a").resolve() == demo.DEFAULT_FIXTURE.resolve()
    # The demo's stages are the real commands: their argv parse as `psr train ...` with the demo's sizes.
    s2 = demo.stage_argv("stage2", cfg, tmp_path, demo.DEFAULT_FIXTURE)
    parsed = cli.build_parser().parse_args(s2)
    assert parsed.stage == "stage2" and parsed.init == str(tmp_path / "stage1") and parsed.steps == cfg.steps_stage2
    from psr_train.run import config_from_args

    config = config_from_args(parsed)
    assert config.steps == cfg.steps_stage2 and config.eval_flow_steps == 2 and config.data.eval_batches == 1


def test_demo_closed_loop_command_and_summary(tmp_path):
    """>= 10 episodes on the demo's own seed schedule (1000 + i, not reproduce's 10000 + i), the ensembling
    option passed through, and summary.json's closed_loop.successes / .episodes counted from the trials."""
    from psr_eval.programs import cli

    cfg = demo.demo_preset("sim_tiny")
    assert cfg.eval_episodes >= 10 and cfg.eval_seed == 1000 and cfg.ensemble_decay is None
    parsed = cli.build_parser().parse_args(demo.closed_loop_argv(cfg, tmp_path / "policy"))
    assert (parsed.episodes, parsed.seed, parsed.replan_interval) == (cfg.eval_episodes, 1000, (cfg.replan_interval,))
    assert parsed.task == "plug_insertion" and parsed.ensemble_decay is None and parsed.max_steps is None
    args = cli.build_parser().parse_args(["demo", "--ensemble-decay", "0.05", "--eval-episodes", "12"])
    cfg = demo.demo_preset("sim_tiny", ensemble_decay=args.ensemble_decay, eval_episodes=args.eval_episodes)
    parsed = cli.build_parser().parse_args(demo.closed_loop_argv(cfg, tmp_path / "policy"))
    assert parsed.ensemble_decay == 0.05 and parsed.episodes == 12
    closed = {"task": "plug_insertion", "policy": "x", "success_rate": 2 / 3, "wilson95": [0.2, 0.9],
              "trials": [{"success": True}, {"success": False}, {"success": True}]}
    summary = demo.closed_loop_summary(cfg, closed)
    assert summary["successes"] == 2 and summary["episodes"] == 3 and summary["psr_vla"] == closed
    assert summary["ensemble_decay"] == 0.05 and summary["eval_seed"] == 1000


@pytest.mark.slow
def test_psr_demo_smoke_end_to_end(tmp_path):
    summary = demo.run_demo(demo.demo_preset("smoke"), tmp_path / "demo", log=lambda s: None)
    on_disk = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert set(on_disk["stages"]) == {"data", "stage1", "stage2", "closed_loop", "closed_loop_knockout"}
    assert on_disk["data"]["episodes"] == {"train": 3, "heldout": 1}
    for stage in ("stage1", "stage2"):
        assert all(math.isfinite(x) for x in on_disk[stage]["loss"])
    for target in ("ft", "effort", "displacement"):
        h = on_disk["stage1"]["heldout"][target]
        assert h["count"] > 0 and h["mse"] >= 0 and h["persistence_mse"] >= 0
    for key in ("untrained", "trained", "zero_action"):
        assert on_disk["stage2"]["heldout_actions"][key]["count"] > 0
    assert (tmp_path / "demo" / "stage2" / "policy" / "policy.json").is_file()
    lo, hi = on_disk["closed_loop"]["psr_vla"]["wilson95"]
    assert 0.0 <= lo <= hi <= 1.0
    assert on_disk["closed_loop"]["episodes"] == 1 and on_disk["closed_loop"]["successes"] in (0, 1)
    knocked = on_disk["closed_loop"]["knockout_touch"]
    assert knocked["knockout"] == ["effort", "ft"] == knocked["psr_vla"]["knockout"]
    assert knocked["episodes"] == 1 and knocked["successes"] in (0, 1)
    assert [t["seed"] for t in knocked["psr_vla"]["trials"]] == [t["seed"] for t in on_disk["closed_loop"]["psr_vla"]["trials"]]
    assert summary["total_wall_s"] == pytest.approx(on_disk["total_wall_s"])


def test_default_demo_is_the_sim_recipe_with_dart_data(tmp_path):
    """The default demo trains the `sim` preset (no checkpoint: its pi0.5 is drawn from pi05_seed and
    carried from Stage 1 to Stage 2 by --init) on DART demonstrations, and its commands parse as written."""
    from psr_eval.programs import cli
    from psr_train.run import config_from_args

    cfg = demo.demo_preset("default")
    assert cfg == demo.demo_preset("sim") and cfg.train_preset == "sim" and cfg.inject_noise == 0.005
    data = cli.build_parser().parse_args(demo.data_argv(cfg, tmp_path))
    assert data.inject_noise == 0.005 and data.action_space == "joint" and data.episodes == cfg.episodes
    for stage in ("stage1", "stage2"):
        argv = demo.stage_argv(stage, cfg, tmp_path, demo.DEFAULT_FIXTURE)
        assert "--pi05" not in argv
        config = config_from_args(cli.build_parser().parse_args(argv))
        assert config.pi05_seed == 0 and config.pi05.siglip.patch_size == (16, 16)
        assert config.steps == (cfg.steps_stage1 if stage == "stage1" else cfg.steps_stage2)
    assert "--inject-noise" not in demo.data_argv(demo.demo_preset("sim_tiny"), tmp_path)
    with pytest.raises(ValueError, match="train_preset"):
        demo.DemoConfig(train_preset="paper")


def test_sim_tiny_demo_stages_share_the_decoder_heads(tmp_path):
    """The default demo's two commands resolve to TrainConfigs whose PSR parts agree (Stage 2's --init reads
    the Stage-1 decoder, so its head options must match), with the residual heads and their history filter."""
    from psr_eval.programs import cli
    from psr_train.run import config_from_args

    cfg = demo.demo_preset("sim_tiny")
    configs = {stage: config_from_args(cli.build_parser().parse_args(demo.stage_argv(stage, cfg, tmp_path,
                                                                                      demo.DEFAULT_FIXTURE)))
               for stage in ("stage1", "stage2")}
    assert configs["stage1"].psr == configs["stage2"].psr
    assert configs["stage1"].psr.decoder.residual and configs["stage1"].psr.decoder.history_filter
    assert configs["stage1"].steps == cfg.steps_stage1 and configs["stage2"].steps == cfg.steps_stage2
    assert configs["stage2"].data.eval_batches == cfg.eval_batches
    assert configs["stage1"].data.eval_batches == cfg.eval_batches_stage1
    args = cli.build_parser().parse_args(["demo", "--data-seed", "500"])
    assert args.data_seed == 500 and demo.demo_preset("sim_tiny", data_seed=args.data_seed).data_seed == 500
