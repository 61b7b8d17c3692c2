"""Saved PSR-VLA policies: `psr_vla.config_to_dict` / `config_from_dict`, `psr_train.policy.save_policy` /
`load_policy`, and `psr sim eval --policy DIR`.

Fast: the config's JSON round trip for the presets and a fixture-fitted config; save -> load of a small
policy (real expert episode for the norm stats and the tokenizer, non-zero injections) gives bit-identical
parameters, the same config and window, the same `infer` chunk on the same observation, no decoder on disk;
bad directories are errors naming the path; the CLI evaluates a saved policy for one short episode.
Slow: `psr demo` (smoke) writes OUT/policy and `psr sim eval` on it repeats the demo's closed-loop trials.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import shutil

import jax
import numpy as np
import pytest
from psr_eval.programs import cli, demo
from psr_train import prompts
from psr_train.policy import PolicyFormatError, PSRPolicy, load_policy, make_sample_fn, save_policy

from openpi_bridge.checkpoint import CheckpointMismatchError, flatten_params, read_param_metadata
from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig
from openpi_bridge.norm_stats import compute_norm_stats, load_norm_stats
from openpi_bridge.tokenizer import PaligemmaTokenizer
from psr_jax import partition
from psr_jax.data.episode import Episode
from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
from psr_jax.data.windowing import WindowConfig
from psr_jax.psr_vla import PRESETS, PSRVLA, config_from_dict, config_to_dict, tiny_config_for, vla_preset
from psr_jax.vla_parity import perturb_injection

TASK = "plug_insertion"
H = 3  # history frames of the small policy
FLOW_STEPS = 2


# ------------------------------------------------------------------------------------------ config JSON


def _json_round_trip(cfg):
    return config_from_dict(json.loads(json.dumps(config_to_dict(cfg))))


@pytest.mark.parametrize("name", ["paper", "mid", "dummy", "sim"])
def test_preset_configs_round_trip_through_json(name):
    assert set(PRESETS) == {"paper", "mid", "dummy", "sim"}
    cfg = vla_preset(name)
    back = _json_round_trip(cfg)
    assert back == cfg  # dataclass equality: every field, tuples restored (a list would differ)
    assert isinstance(back.pi05.image_keys, tuple) and isinstance(back.pi05.siglip.patch_size, tuple)


def _small_pi05(vocab: int = 512) -> Pi05Config:
    """The policy size of tests/test_demo.py (so the persistent compilation cache serves both)."""
    return Pi05Config(
        paligemma=GemmaConfig(width=32, depth=6, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8),
        action_expert=GemmaConfig(width=16, depth=6, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=8),
        siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=(14, 14)),
        action_dim=16, action_horizon=4, max_token_len=48, vocab_size=vocab, dtype="float32",
        image_resolution=(28, 28),
    )


def test_tiny_config_round_trips_and_unknown_keys_are_named():
    cfg = tiny_config_for(_small_pi05().replace(image_keys=("base_0_rgb", "left_wrist_0_rgb")), alignment="reversed",
                          eta_init=0.5)
    cfg = cfg.replace(psr=cfg.psr.replace(history=H, effort_channels=14, moe=dataclasses.replace(cfg.psr.moe, top_k=1)))
    assert _json_round_trip(cfg) == cfg
    d = config_to_dict(cfg)
    assert d["pi05"]["image_resolution"] == [28, 28] and d["injection"]["alignment"] == "reversed"
    assert d["pi05"]["image_keys"] == ["base_0_rgb", "left_wrist_0_rgb"] and d["psr"]["num_cameras"] == 2
    assert d["psr"]["moe"]["top_k"] == 1
    for where, key in ((("pi05", "siglip"), "patch"), (("psr", "moe"), "experts"), (("injection",), "heads"), ((), "extra")):
        bad = config_to_dict(cfg)
        node = bad
        for k in where:
            node = node[k]
        node[key] = 1
        with pytest.raises(ValueError, match=rf"{'.'.join(('config', *where))} has unknown keys \['{key}'\]"):
            config_from_dict(bad)
    with pytest.raises(ValueError, match=r"config lacks \['psr'\]"):
        config_from_dict({"pi05": d["pi05"]})


# ------------------------------------------------------------------------------------------ save / load


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A small PSR-VLA with non-zero injections, a real expert episode's norm stats, a run-time tokenizer,
    the in-memory policy, and that policy saved to disk."""
    from psr_eval.sim.generate import expert_episodes

    episode = Episode.from_dict(next(expert_episodes(TASK, episodes=1, seed=0, image_size=32)), name="ep0")
    fields = {"ft": episode.ft, "joint_state": episode.joint_state, "joint_effort": episode.joint_effort,
              "action": episode.action}
    stats = {NORM_KEYS[f]: compute_norm_stats(x, key=f) for f, x in fields.items()}
    normalizer = TaskNormalizer({TASK: stats})
    tok_path = prompts.train_tokenizer(prompts.prompt_sentences([episode], normalizer),
                                    tmp_path_factory.mktemp("tok") / "spm", 512)
    base = tiny_config_for(_small_pi05())
    model = PSRVLA(base.replace(psr=base.psr.replace(history=H, effort_channels=14)), remat=False)
    params = perturb_injection(jax.jit(model.init)(jax.random.key(0, impl="rbg")), seed=3, scale=0.5)
    window_config = WindowConfig.from_psr(model.config.psr, image_size=(28, 28))
    rng = jax.random.key(5, impl="rbg")
    policy = PSRPolicy(model, params, normalizer=normalizer, task=TASK,
                       tokenizer=PaligemmaTokenizer(tok_path, max_len=48).tokenize, window_config=window_config,
                       sample_fn=make_sample_fn(model, FLOW_STEPS), rng=rng)
    root = tmp_path_factory.mktemp("saved") / "policy"
    saved = save_policy(root, model=model, params=params, task=TASK, norm_stats_dir_or_stats=stats,
                        tokenizer_model_path=tok_path, window_config=window_config, num_steps=FLOW_STEPS, rng=rng)
    return dict(episode=episode, stats=stats, tok_path=tok_path, model=model, params=params,
                window_config=window_config, policy=policy, root=saved)


def test_save_then_load_is_bit_identical_and_infers_the_same(trained):
    root = trained["root"]
    assert sorted(p.name for p in root.parent.iterdir()) == ["policy"]  # no temporary left beside it
    assert sorted(p.name for p in root.iterdir()) == ["norm_stats", "params", "policy.json", "tokenizer.model"]
    manifest = json.loads((root / "policy.json").read_text())
    assert manifest["format_version"] == 1 and manifest["task"] == TASK and manifest["num_steps"] == FLOW_STEPS
    assert manifest["tokenizer"]["max_len"] == 48 and manifest["window_config"]["image_size"] == [28, 28]

    # The params on disk: served parameters only, pi0.5's part under openpi's own paths.
    on_disk = read_param_metadata(root / "params")
    assert not [p for p in on_disk if p.startswith("psr_decoder")]
    assert {p.split("/")[0] for p in on_disk} == set(partition.PI05_KEYS) | {"psr_encoder", "psr_injection"}
    assert "PaliGemma/llm/layers/attn/q_einsum/w" in on_disk
    pi05_abstract = flatten_params(trained["model"].pi05.abstract_params())  # the tree openpi checkpoints load into
    assert {p: m for p, m in on_disk.items() if p.split("/")[0] in partition.PI05_KEYS} == \
        {p: (tuple(x.shape), np.dtype(x.dtype)) for p, x in pi05_abstract.items()}
    assert load_norm_stats(root / "norm_stats" / TASK / "norm_stats.json")["ft"].allclose(trained["stats"]["ft"], rtol=0, atol=0)
    assert (root / "tokenizer.model").read_bytes() == trained["tok_path"].read_bytes()

    loaded = load_policy(root)
    assert loaded.model.config == trained["model"].config
    assert loaded.window_config == trained["window_config"] and loaded.task == TASK
    want, got = flatten_params(trained["policy"].params), flatten_params(loaded.params)
    assert sorted(got) == sorted(want) and len(got) > 50
    for path, x in want.items():
        assert got[path].dtype == x.dtype and got[path].shape == x.shape, path
        np.testing.assert_array_equal(np.asarray(got[path]), np.asarray(x), err_msg=path)
    assert np.abs(np.asarray(loaded.params["psr_injection"]["out_proj"])).max() > 0.1  # not a zero init

    ep, original = trained["episode"], trained["policy"]
    original.reset()
    loaded.reset()
    original.calls = 0
    for t in range(2):  # two calls: the saved rng gives the same noise at every call index
        a, b = original.infer(ep.observation_at(t))["actions"], loaded.infer(ep.observation_at(t))["actions"]
        assert a.shape == (4, 14) and np.isfinite(a).all()
        np.testing.assert_array_equal(b, a)
    assert not np.array_equal(a, original.infer(ep.observation_at(2))["actions"])  # inputs matter


# bfloat16 vs float32 `infer` of this policy: max abs difference of the raw joint targets (radians) over
# the 4 calls below. Measured on the CPU (jax 0.10): 0.0027-0.021 per call, actions up to 2.0 rad; the
# bound is 2.3x the largest (the printed BF16_MEASURED line shows the numbers of a run).
BF16_ATOL = 0.05


def test_bfloat16_policy_is_stored_and_run_in_bfloat16_and_agrees_with_float32(trained, tmp_path):
    model, params = trained["model"], trained["params"]
    root = save_policy(tmp_path / "bf16", model=model, params=params, task=TASK, norm_stats_dir_or_stats=trained["stats"],
                       tokenizer_model_path=trained["tok_path"], window_config=trained["window_config"],
                       num_steps=FLOW_STEPS, rng=jax.random.key(5, impl="rbg"), dtype="bfloat16")
    assert json.loads((root / "policy.json").read_text())["dtype"] == "bfloat16"
    assert "dtype" not in json.loads((trained["root"] / "policy.json").read_text()) or \
        json.loads((trained["root"] / "policy.json").read_text())["dtype"] == "float32"
    on_disk = read_param_metadata(root / "params")
    floats = {p: d for p, (_, d) in on_disk.items() if np.issubdtype(d, np.floating) or d.name == "bfloat16"}
    assert floats and {d.name for d in floats.values()} == {"bfloat16"}
    f32_bytes = sum(int(np.prod(s)) * d.itemsize for s, d in read_param_metadata(trained["root"] / "params").values())
    bf16_bytes = sum(int(np.prod(s)) * d.itemsize for s, d in on_disk.values())
    assert bf16_bytes == f32_bytes // 2

    bf16 = load_policy(root)  # the policy's own dtype
    assert {np.dtype(x.dtype).name for x in jax.tree.leaves(bf16.params)} == {"bfloat16"}
    assert bf16.model.config.pi05.dtype == "bfloat16" and bf16.model.config.psr.dtype == "bfloat16"
    f32 = load_policy(trained["root"])
    assert {np.dtype(x.dtype).name for x in jax.tree.leaves(f32.params)} == {"float32"}
    assert f32.model.config == model.config  # float32: the trained activation dtypes
    up = load_policy(root, dtype="float32")  # override: the bf16 values, run in float32
    assert up.model.config == model.config
    # override: the values and the program of `bf16` (its compiled sample_fn is shared: same config)
    down = load_policy(trained["root"], dtype="bfloat16", sample_fn=bf16._sample)
    full = flatten_params(params)
    for path, x in flatten_params(bf16.params).items():  # the served parameters (no decoder)
        rounded = np.asarray(full[path]).astype(jax.numpy.bfloat16)
        np.testing.assert_array_equal(np.asarray(x), rounded, err_msg=path)
        np.testing.assert_array_equal(np.asarray(flatten_params(up.params)[path]), rounded.astype(np.float32))
    with pytest.raises(ValueError, match="float16"):
        load_policy(root, dtype="float16")

    ep, diffs = trained["episode"], []
    for t in range(4):
        obs = ep.observation_at(t)
        a32, a16 = f32.infer(obs)["actions"], bf16.infer(obs)["actions"]
        assert a16.dtype == np.float32 and np.isfinite(a16).all()
        np.testing.assert_array_equal(down.infer(obs)["actions"], a16)
        diffs.append(float(np.abs(a16 - a32).max()))
    print(f"BF16_MEASURED max |bf16 - f32| per call {diffs}; action scale {float(np.abs(a32).max()):.3f}")
    assert max(diffs) <= BF16_ATOL, diffs
    assert max(diffs) > 0  # it did run in bfloat16

    # psr serve: the policy's own dtype by default (metadata and start-up line name it), --dtype overrides.
    from psr_train.serve import PolicyServer

    assert cli.build_parser().parse_args(["serve", "--policy", str(root)]).dtype is None
    assert cli.build_parser().parse_args(["serve", "--policy", str(root), "--dtype", "float32"]).dtype == "float32"
    for policy, want in ((bf16, "bfloat16"), (up, "float32")):
        server = PolicyServer(policy, policy_dir=str(root), max_batch=1, api_key=None, max_message_bytes=2**20)
        assert server.metadata["policy"]["dtype"] == want
        server.close()


def test_bad_policy_directories_are_named_errors(trained, tmp_path):
    with pytest.raises(FileNotFoundError, match=f"policy directory {tmp_path / 'nope'} does not exist"):
        load_policy(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match=f"{tmp_path / 'policy.json'} is missing"):
        load_policy(tmp_path)

    copy = tmp_path / "copy"
    shutil.copytree(trained["root"], copy)
    shutil.rmtree(copy / "params")
    with pytest.raises(FileNotFoundError, match=f"incomplete: {copy / 'params'} is missing"):
        load_policy(copy)
    manifest = json.loads((copy / "policy.json").read_text())
    (copy / "policy.json").write_text(json.dumps({**manifest, "config": {**manifest["config"], "extra": 1}}))
    with pytest.raises(PolicyFormatError, match=r"config has unknown keys \['extra'\]"):
        load_policy(copy)
    (copy / "policy.json").write_text(json.dumps({**manifest, "format_version": 7}))
    with pytest.raises(PolicyFormatError, match="format_version 7"):
        load_policy(copy)
    (copy / "policy.json").write_text("{not json")
    with pytest.raises(PolicyFormatError, match="not valid JSON"):
        load_policy(copy)

    model, params = trained["model"], trained["params"]
    kwargs = dict(model=model, task=TASK, norm_stats_dir_or_stats=trained["stats"],
                  tokenizer_model_path=trained["tok_path"], window_config=trained["window_config"], num_steps=2)
    with pytest.raises(FileExistsError, match="already exists"):
        save_policy(trained["root"], params=params, **kwargs)
    broken = {**params, "psr_injection": {k: v for k, v in params["psr_injection"].items() if k != "out_proj"}}
    with pytest.raises(CheckpointMismatchError, match="missing in checkpoint: psr_injection/out_proj"):
        save_policy(tmp_path / "broken", params=broken, **kwargs)
    with pytest.raises(ValueError, match=r"norm stats lack keys \['joint_effort'\]"):
        save_policy(tmp_path / "broken", params=params,
                    **{**kwargs, "norm_stats_dir_or_stats": {k: v for k, v in trained["stats"].items() if k != "joint_effort"}})
    with pytest.raises(ValueError, match="window_config.history is 5, the model needs 3"):
        save_policy(tmp_path / "broken", params=params, **{**kwargs, "window_config": trained["window_config"].replace(history=5)})
    assert not (tmp_path / "broken").exists() and not list(tmp_path.glob(".broken*"))  # nothing half-written

    # Overwriting swaps the whole directory in: the params on disk are the new ones.
    target = tmp_path / "over"
    shutil.copytree(trained["root"], target)
    changed = perturb_injection(params, seed=9, scale=0.5)
    save_policy(target, params=changed, overwrite=True, **kwargs)
    np.testing.assert_array_equal(load_policy(target).params["psr_injection"]["out_proj"],
                                  np.asarray(changed["psr_injection"]["out_proj"]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy", "over"]


def test_manifest_names_the_method_and_one_written_before_methods_loads_as_psr_vla(trained, tmp_path):
    manifest = json.loads((trained["root"] / "policy.json").read_text())
    assert manifest["method"] == "psr_vla" and manifest["config"] == config_to_dict(trained["model"].config)
    old = tmp_path / "old"
    shutil.copytree(trained["root"], old)
    (old / "policy.json").write_text(json.dumps({k: v for k, v in manifest.items() if k != "method"}))
    loaded = load_policy(old)
    assert isinstance(loaded.model, PSRVLA) and loaded.model.config == trained["model"].config
    assert loaded.name == "psr_vla"
    (old / "policy.json").write_text(json.dumps({**manifest, "method": "forcevla3"}))
    with pytest.raises(PolicyFormatError, match="unknown method 'forcevla3'"):
        load_policy(old)


def test_cli_eval_runs_a_saved_policy(trained, tmp_path, capsys):
    out = tmp_path / "res.json"
    rc = cli.main(["sim", "eval", "--task", TASK, "--policy", str(trained["root"]), "--episodes", "1",
                   "--image-size", "32", "--max-steps", "6", "--replan-interval", "2", "--seed", "3",
                   "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert list(res) == ["task", "policy", "knockout", "success_rate", "wilson95", "trials", "task_version"]
    assert res["task"] == TASK and res["policy"] == str(trained["root"])
    (trial,) = res["trials"]
    assert trial["seed"] == 3 and 1 <= trial["steps"] <= 6 and trial["infer_calls"] == -(-trial["steps"] // 2)
    assert res["success_rate"] == float(trial["success"])
    lo, hi = res["wilson95"]
    assert 0.0 <= lo <= res["success_rate"] <= hi <= 1.0
    assert f"{TASK} [{trained['root']}]" in capsys.readouterr().out

    rc = cli.main(["sim", "eval", "--task", "board_wiping", "--policy", str(trained["root"]), "--episodes", "1"])
    assert rc == 2
    assert f"was trained for task '{TASK}', not for --task 'board_wiping'" in capsys.readouterr().err


def test_multi_task_policy_normalizes_by_the_task_and_records_its_camera_size(trained, tmp_path, capsys):
    """A policy of a multi-task dataset keeps every task's norm stats (policy.json "tasks"), normalizes each
    episode or request with its own task's, and records its data's camera size, at which `psr sim eval`
    renders unless --image-size says otherwise. A serve request's "task" must be one of them."""
    from psr_eval.sim.cli import policy_image_size
    from psr_train.serve_requests import BadRequest, RequestSpec, check_request

    ep = trained["episode"]
    other = {NORM_KEYS[f]: compute_norm_stats(2.0 * x + 1.0, key=f) for f, x in
             {"ft": ep.ft, "joint_state": ep.joint_state, "joint_effort": ep.joint_effort, "action": ep.action}.items()}
    kwargs = dict(model=trained["model"], params=trained["params"], task=TASK, norm_stats_dir_or_stats=trained["stats"],
                  tokenizer_model_path=trained["tok_path"], window_config=trained["window_config"],
                  num_steps=FLOW_STEPS, rng=jax.random.key(5, impl="rbg"))
    root = save_policy(tmp_path / "multi", norm_stats_by_task={"board_wiping": other, TASK: trained["stats"]},
                       camera_image_size=(32, 32), **kwargs)
    manifest = json.loads((root / "policy.json").read_text())
    assert manifest["tasks"] == ["board_wiping", TASK] and manifest["camera_image_size"] == [32, 32]
    assert sorted(p.name for p in (root / "norm_stats").iterdir()) == ["board_wiping", TASK]
    assert load_norm_stats(root / "norm_stats" / "board_wiping")["ft"].allclose(other["ft"], rtol=0, atol=0)

    loaded = load_policy(root)
    assert sorted(loaded.normalizer.stats) == ["board_wiping", TASK] and loaded.task == TASK
    obs = ep.observation_at(0)
    a = loaded.fork().infer(obs)["actions"]
    np.testing.assert_array_equal(a, load_policy(trained["root"]).infer(obs)["actions"])  # TASK: as before
    twin = loaded.fork()
    twin.task = "board_wiping"  # what a request's "task" (or an episode of that task) selects
    b = twin.infer(obs)["actions"]
    assert not np.allclose(a, b)  # the other task's stats normalize the inputs and unnormalize the chunk

    spec = RequestSpec.for_policy(loaded)
    assert spec.tasks == ("board_wiping", TASK) and spec.metadata()["tasks"] == ["board_wiping", TASK]
    req = check_request(spec, {"task": "board_wiping"})
    assert (req.kind, req.task, req.reset) == ("reset", "board_wiping", False)
    with pytest.raises(BadRequest, match=r"observation\['task'\]: expected one of the policy's tasks "
                                         r"\['board_wiping', 'plug_insertion'\], got 'press_fit_assembly'"):
        check_request(spec, {"task": "press_fit_assembly"})

    assert policy_image_size(str(root)) == 32 and policy_image_size(str(trained["root"])) is None
    assert cli.main(["sim", "eval", "--task", "board_wiping", "--policy", str(root), "--episodes", "1",
                     "--max-steps", "1"]) == 0
    assert "cameras 32 px" in capsys.readouterr().out
    assert cli.main(["sim", "eval", "--task", "board_wiping", "--policy", str(root), "--episodes", "1",
                     "--max-steps", "1", "--image-size", "40"]) == 0
    assert "cameras 40 px" in capsys.readouterr().out
    assert cli.main(["sim", "eval", "--task", "press_fit_assembly", "--policy", str(root), "--episodes", "1"]) == 2
    assert "was trained for task ['board_wiping', 'plug_insertion'], not for --task 'press_fit_assembly'" in \
        capsys.readouterr().err


def test_corrupt_policy_params_give_only_the_error_line(trained, tmp_path):
    """`psr sim eval --policy` on a policy whose params/d/ file is corrupt: exit 2, and stderr is the one
    error line plus at most orbax's one-line warning (no "Event loop is closed" tracebacks)."""
    import subprocess
    import sys

    root = tmp_path / "policy"
    shutil.copytree(trained["root"], root)
    (data,) = (root / "params" / "d").iterdir()
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    run = subprocess.run([sys.executable, "-c", "import sys; from psr_eval.programs.cli import main; sys.exit(main())",
                          "sim", "eval", "--task", TASK, "--policy", str(root), "--episodes", "1"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stderr
    lines = [line for line in run.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if "truncated or corrupt" in line and str(root / "params") in line]
    others = [line for line in lines if line not in errors]
    assert len(errors) == 1, run.stderr
    assert len(others) <= 1 and all(line.startswith("WARNING:absl:") for line in others), run.stderr


@pytest.mark.slow
def test_demo_policy_reproduces_its_closed_loop_trials(tmp_path, capsys):
    summary = demo.run_demo(demo.demo_preset("smoke"), tmp_path / "demo", log=lambda s: None)
    policy_dir = tmp_path / "demo" / "stage2" / "policy"  # written by the demo's `psr train stage2`
    assert summary["policy"]["dir"] == str(policy_dir.resolve())
    command = summary["policy"]["eval_command"]
    assert f"--policy {policy_dir.resolve()}" in command
    out = tmp_path / "again.json"
    args = shlex.split(command)[1:] + ["--out", str(out)]  # "psr sim eval ..." -> the CLI's argv
    assert cli.main(args) == 0
    again = json.loads(out.read_text())
    ours = summary["closed_loop"]["psr_vla"]
    assert [{k: t[k] for k in ("seed", "success", "steps", "failure", "infer_calls")} for t in again["trials"]] == \
        [{k: t[k] for k in ("seed", "success", "steps", "failure", "infer_calls")} for t in ours["trials"]]
    assert again["success_rate"] == ours["success_rate"]


# ------------------------------------------------------------------------------------------ delta actions


def _delta_policy_parts(trained):
    """The sim's arm-joint delta mask, the window with it, and the episode's stats with the delta stats."""
    from psr_eval.sim.generate import arm_joint_mask

    from psr_jax.data.delta_actions import compute_delta_stats, delta_key

    ep, k = trained["episode"], trained["window_config"].action_horizon
    mask = tuple(arm_joint_mask().tolist())
    stats = {**trained["stats"], delta_key(k): compute_delta_stats([(ep.action, ep.joint_state)], k)}
    return mask, trained["window_config"].replace(delta_action_mask=mask), stats, delta_key(k)


def test_delta_policy_round_trips_its_mask_and_infers_absolute_targets(trained, tmp_path):
    from psr_eval.sim.generate import input_channel_masks

    from openpi_bridge.norm_stats import quantile_unnormalize
    from psr_jax.data.delta_actions import effective_action_stats

    mask, window_config, stats, key = _delta_policy_parts(trained)
    root = save_policy(tmp_path / "delta", model=trained["model"], params=trained["params"], task=TASK,
                       norm_stats_dir_or_stats=stats, tokenizer_model_path=trained["tok_path"],
                       window_config=window_config, num_steps=FLOW_STEPS, rng=jax.random.key(5, impl="rbg"),
                       action_space="joint", input_masks=input_channel_masks(TASK))
    manifest = json.loads((root / "policy.json").read_text())
    assert manifest["delta_action_mask"] == list(mask) and manifest["action_space"] == "joint"
    assert manifest["input_channel_masks"] == input_channel_masks(TASK)
    assert "delta_action_mask" not in manifest["window_config"]  # one place for it
    loaded = load_policy(root)
    assert loaded.window_config == window_config and loaded.delta_action_mask.tolist() == list(mask)
    assert loaded.action_space == "joint" and loaded.input_masks["ft"].tolist() == [False] * 6 + [True] * 6

    obs = trained["episode"].observation_at(5)
    twin = loaded.fork()
    batch, rng = twin.prepare(obs)
    normalized = twin.sample_batch([batch], [rng])[0]
    raw = quantile_unnormalize(normalized[:, :14], effective_action_stats(stats["actions"], stats[key], mask))
    want = (raw.astype(np.float64) + np.where(mask, obs["joint_state"], 0.0)).astype(np.float32)  # by hand
    got = twin.finish(normalized)["actions"]
    np.testing.assert_array_equal(got, want)
    grippers = [6, 13]  # absolute: exactly the absolute stats' unnormalization
    np.testing.assert_array_equal(got[:, grippers], quantile_unnormalize(normalized[:, :14], stats["actions"])[:, grippers])
    np.testing.assert_array_equal(loaded.fork().infer(obs)["actions"], got)  # infer: the same call 0
    # the channel config reaches the served window: the idle (left) arm's channels are masked
    assert not batch["ft_mask"][0, :6].any() and batch["ft_mask"][0, 6:].all()
    assert not batch["joint_mask"][0, :7].any() and batch["joint_mask"][0, 7:14].all()


def test_a_policy_written_before_delta_actions_loads_as_absolute(trained, tmp_path):
    from openpi_bridge.norm_stats import quantile_unnormalize

    manifest = json.loads((trained["root"] / "policy.json").read_text())
    assert manifest["delta_action_mask"] == [False] * 14 and manifest["action_space"] == "joint"
    assert manifest["input_channel_masks"] is None
    old = tmp_path / "old"
    shutil.copytree(trained["root"], old)
    new_keys = ("delta_action_mask", "action_space", "input_channel_masks")
    (old / "policy.json").write_text(json.dumps({k: v for k, v in manifest.items() if k not in new_keys}))
    loaded = load_policy(old)
    assert not loaded.delta_action_mask.any() and loaded.action_space == "joint" and loaded.input_masks is None
    assert loaded.window_config == trained["window_config"]
    twin = loaded.fork()
    batch, rng = twin.prepare(trained["episode"].observation_at(3))
    normalized = twin.sample_batch([batch], [rng])[0]
    np.testing.assert_array_equal(twin.finish(normalized)["actions"],
                                  quantile_unnormalize(normalized[:, :14], trained["stats"]["actions"]))


def test_sim_eval_executes_the_absolute_targets_of_a_delta_policys_chunks(trained):
    """A policy whose model always answers one fixed normalized delta chunk: every action the closed loop
    executes is that chunk's element unnormalized with the delta stats plus the joint state of the
    observation the chunk was asked with (grippers: the absolute value), computed here by hand."""
    from psr_eval.sim.env import SimConfig, SimEnv
    from psr_eval.sim.evaluate import rollout

    from openpi_bridge.norm_stats import quantile_unnormalize
    from psr_jax.data.delta_actions import effective_action_stats

    mask, window_config, stats, key = _delta_policy_parts(trained)
    k, a = window_config.action_horizon, trained["model"].config.pi05.action_dim
    fixed = np.random.default_rng(0).uniform(-1, 1, (1, k, a)).astype(np.float32)
    policy = PSRPolicy(trained["model"], trained["params"], normalizer=TaskNormalizer({TASK: stats}), task=TASK,
                       tokenizer=PaligemmaTokenizer(trained["tok_path"], max_len=48).tokenize,
                       window_config=window_config, sample_fn=lambda params, rng, obs, sensors: fixed)
    replan = 3
    with SimEnv(TASK, SimConfig(image_size=32, render=True, max_steps=7)) as env:
        trial, rec = rollout(env, policy, 20000, replan_interval=replan, record=True)
    raw = quantile_unnormalize(fixed[0, :, :14], effective_action_stats(stats["actions"], stats[key], mask))
    assert len(rec.actions) == trial.steps >= 4 and policy.calls == -(-trial.steps // replan)
    for t, action in enumerate(rec.actions):
        start = rec.observations[t - t % replan]["joint_state"]  # the state the chunk was asked with
        want = (raw[t % replan].astype(np.float64) + np.where(mask, start, 0.0)).astype(np.float32)
        np.testing.assert_array_equal(action, want, err_msg=f"step {t}")
