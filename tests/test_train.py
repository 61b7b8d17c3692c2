"""`psr train stage1|stage2` (psr_train.run): sharding, optimizer state, exact resume, multi-host, errors.

Everything runs the real CLI on a tiny dataset written by `psr sim generate` (4 episodes, 32 px) and a
small random pi0.5 (28 px images: 4 tokens per camera, 6 layers, width 32) saved as an openpi `params/`
checkpoint, both made once per session, with a 3-layer PSR encoder. Runs with several simulated CPU
devices are subprocesses, since the device count (XLA_FLAGS) must be set before jax is imported.

    1 device      stage1 5 steps, stage2 5 steps (--init none)          in this process
    8 devices     the same, --mesh batch=2,fsdp=4                       one subprocess
    2 x 4 devices stage1, jax.distributed, --mesh batch=2,fsdp=4        two subprocesses (slow)
    2 x 4 devices stage2 writes policy/ (= the 1-device run's), resumed on 1 device   (slow)
    kill -9       stage1 killed right after its step-2 checkpoint, resumed (slow)

The Stage-2 runs with a parameter EMA (exact resume, 2 devices, the bfloat16 policy) are
tests/test_train_stage2.py's, on the same setup (a file of its own: xdist spreads files over its workers).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import shutil
import signal
import socket
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from conftest import FIXTURES
from psr_eval.programs import cli
from psr_train import config as cfg_lib

from openpi_bridge.checkpoint import save_params
from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig
from openpi_bridge.pi05 import Pi05

ROOT = pathlib.Path(__file__).resolve().parents[1]
STEPS = 5

SMALL_PI05 = Pi05Config(
    paligemma=GemmaConfig(width=32, depth=6, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=8),
    action_expert=GemmaConfig(width=16, depth=6, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=8),
    siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=(14, 14)),
    action_dim=16, action_horizon=4, max_token_len=48, vocab_size=512, dtype="float32", image_resolution=(28, 28),
)


def small_overrides(tokenizer: pathlib.Path) -> list[str]:
    """--set items turning the sim_tiny preset into the small model of these tests."""
    base = cfg_lib.preset("sim_tiny", "stage1").to_dict()
    want = dict(base, pi05=cfg_lib._jsonable(dataclasses.asdict(SMALL_PI05)))
    items = [f"{k}={','.join(map(str, v)) if isinstance(v, list) else v}"
             for k, v in cfg_lib._flat(want).items() if k.startswith("pi05.") and cfg_lib._flat(base)[k] != v]
    return items + [
        "psr.horizon=4", "psr.action_dim=16", "psr.image_token_width=32", "psr.image_tokens_per_camera=4",
        "psr.history=3", f"data.tokenizer={tokenizer}", "data.eval_batches=0", "data.prefetch=0",
        # One layer of each encoder stage (modality, fusion, refinement: 3 levels, 3 injection sites in the
        # expert's 6 layers): every code path of the program, less XLA compilation than 2+3+1.
        "psr.num_modality_layers=1", "psr.num_fusion_layers=1",
        "sharding.min_size=64", "eval_flow_steps=2", "optimizer.warmup_steps=2", "optimizer.decay_steps=20",
    ]


def small_training_setup(root: pathlib.Path) -> dict:
    """In `root`: a 4-episode dataset, the small pi0.5 checkpoint, a tokenizer, the common --set list
    (shared with the other training-program tests)."""
    from psr_train.prompts import prompt_sentences, train_tokenizer

    from psr_jax.data.normalization import TaskNormalizer
    from psr_jax.data.rlds import TRAIN, RLDSDataset

    data = root / "dataset"
    assert cli.main(["sim", "generate", "--task", "plug_insertion", "--episodes", "4", "--out", str(data),
                     "--image-size", "32", "--heldout-fraction", "0.25"]) == 0
    pi05_dir = root / "pi05" / "params"
    save_params(pi05_dir, jax.device_get(jax.jit(Pi05(SMALL_PI05).init)(jax.random.key(0))))
    ds = RLDSDataset(data)
    tok = train_tokenizer(prompt_sentences(ds.episodes(TRAIN), TaskNormalizer({t: ds.norm_stats(t) for t in ds.tasks})),
                          root / "tok" / "spm", 512)
    return {"root": root, "data": data, "pi05": pi05_dir, "sets": small_overrides(tok), "ds": ds}


@pytest.fixture(scope="session")
def setup(small_training):
    """The dataset, the small pi0.5 checkpoint, a tokenizer, the common --set list (conftest's, made once
    per session with small_training_setup)."""
    return small_training


def argv(setup, stage: str, out: pathlib.Path, *extra: str) -> list[str]:
    a = ["train", stage, "--preset", "sim_tiny", "--data", str(setup["data"]), "--pi05", str(setup["pi05"]),
         "--out", str(out), "--steps", str(STEPS), "--eval-every", "0", "--save-every", "2"]
    if stage == "stage2":
        a += ["--init", "none"]
    for s in setup["sets"]:
        a += ["--set", s]
    return a + list(extra)


def losses(run_dir: pathlib.Path) -> list[float]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    return [r["loss"] for r in rows if "loss" in r]


def subprocess_env(devices: int) -> dict[str, str]:
    env = dict(os.environ)
    # Generous collective timeouts: on a loaded machine the 8 device threads of one all-reduce can take
    # longer than XLA's default 40 s to meet (it then aborts the process).
    env["XLA_FLAGS"] = (f"--xla_force_host_platform_device_count={devices} "
                        "--xla_cpu_collective_call_terminate_timeout_seconds=900 "
                        "--xla_cpu_collective_timeout_seconds=900")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    env.setdefault("MUJOCO_GL", "egl")
    return env


def psr_subprocess(*argvs: list[str], devices: int) -> subprocess.Popen:
    """One python process running `psr ARGV` for each argv in turn (one jax start-up for all)."""
    code = ("import sys, json; from psr_eval.programs.cli import main\n"
            f"for a in json.loads({json.dumps(json.dumps(list(argvs)))}):\n"
            "    rc = main(a)\n    if rc: sys.exit(rc)\n")
    return subprocess.Popen([sys.executable, "-c", code], env=subprocess_env(devices), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 600) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out[-4000:]
    return out


@pytest.fixture(scope="session")
def runs_one(small_stage1_run):
    """Stage 1 on 1 device (this process): the reference of the resume and error tests (conftest's run,
    shared with test_eval_methods.py)."""
    return {"s1_1": small_stage1_run}


@pytest.fixture(scope="session")
def runs_s1_8(setup, runs_one):
    """Stage 1 on 8 simulated devices (mesh batch=2,fsdp=4, a subprocess), after the 1-device run."""
    root = setup["root"]
    _finish(psr_subprocess(argv(setup, "stage1", root / "s1_8", "--mesh", "batch=2,fsdp=4"), devices=8))
    return {**runs_one, "s1_8": root / "s1_8"}


@pytest.fixture(scope="session")
def run_s2_1(setup):
    """Stage 2 on 1 device (this process)."""
    assert cli.main(argv(setup, "stage2", setup["root"] / "s2_1")) == 0
    return setup["root"] / "s2_1"


@pytest.fixture(scope="session")
def runs(setup, runs_s1_8, run_s2_1):
    """Stage 2 on 1 device (this process) and on 8 simulated devices (a subprocess), one after the other."""
    root = setup["root"]
    _finish(psr_subprocess(argv(setup, "stage2", root / "s2_8", "--mesh", "batch=2,fsdp=4"), devices=8))
    return {**runs_s1_8, **{k: root / k for k in ("s2_1", "s2_8")}}


# ------------------------------------------------------------------------------------------ schedule


def test_learning_rate_schedule_is_openpis():
    """openpi's CosineDecaySchedule: init peak/(warmup+1), linear to peak at warmup, cosine to decay_lr at
    decay_steps (counted from step 0); step 0 already moves the parameters."""
    o = cfg_lib.OptimizerConfig(peak_lr=2e-5, decay_lr=2e-6, warmup_steps=5_000, decay_steps=55_000)
    s = o.schedule()

    def openpi(step):  # openpi's formula written out
        if step < o.warmup_steps:
            init = o.peak_lr / (o.warmup_steps + 1)
            return init + (o.peak_lr - init) * step / o.warmup_steps
        frac = min(step - o.warmup_steps, o.decay_steps - o.warmup_steps) / (o.decay_steps - o.warmup_steps)
        return o.decay_lr + (o.peak_lr - o.decay_lr) * 0.5 * (1 + np.cos(np.pi * frac))

    for step in (0, 1, 2_500, 5_000, 10_000, 30_000, 55_000, 60_000):
        # abs: optax evaluates the warmup as (init - peak) (1 - frac) + peak in float32 (its ulp at 2e-5 ~ 2e-12)
        assert float(s(step)) == pytest.approx(openpi(step), rel=1e-5, abs=1e-11), step
    assert float(s(0)) == pytest.approx(2e-5 / 5_001, abs=1e-11) and float(s(0)) > 1e-9
    assert float(s(55_000)) == pytest.approx(2e-6)
    paper = cfg_lib.preset("paper", "stage1").optimizer
    assert (paper.peak_lr, paper.decay_lr, paper.warmup_steps, paper.decay_steps) == (2e-5, 2e-6, 5_000, 55_000)


def test_set_overrides_and_typos():
    c = cfg_lib.apply_overrides(cfg_lib.preset("sim_tiny", "stage1"),
                                ["optimizer.decay_steps=3", "optimizer.warmup_steps=1", "psr.width=64",
                                 "injection.alignment=shared_z6", "frozen_dtype=bfloat16", "data.tokenizer=none"])
    assert (c.optimizer.decay_steps, c.psr.width, c.injection.alignment, c.frozen_dtype) == (3, 64, "shared_z6",
                                                                                              "bfloat16")
    assert cfg_lib.TrainConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    with pytest.raises(cfg_lib.ConfigError, match="did you mean psr.width"):
        cfg_lib.apply_overrides(c, ["psr.widht=3"])
    with pytest.raises(cfg_lib.ConfigError, match="did you mean optimizer"):
        cfg_lib.apply_overrides(c, ["optimzer.peak_lr=1"])
    with pytest.raises(cfg_lib.ConfigError, match="expected int"):
        cfg_lib.apply_overrides(c, ["psr.width=wide"])
    args = cli.build_parser().parse_args(["train", "stage2", "--data", "d", "--out", "o", "--init", "none"])
    assert args.stage == "stage2" and args.preset == "sim_tiny"


# ------------------------------------------------------------------------------------------ sharding


def _check_eight_vs_one(runs: dict, stage: str) -> None:
    one, eight = np.asarray(losses(runs[f"{stage}_1"])), np.asarray(losses(runs[f"{stage}_8"]))
    assert len(one) == len(eight) == STEPS
    np.testing.assert_allclose(eight, one, rtol=1e-5, err_msg=stage)
    report = json.loads((runs[f"{stage}_8"] / "result.json").read_text())["sharding"]
    assert (report["batch"], report["fsdp"]) == (2, 4)
    assert report["fsdp_sharded_leaves"] > 10, report
    assert report["max_bytes_ratio"] <= 1.1, report


def test_eight_devices_equal_one_device_and_hold_a_quarter_stage1(runs_s1_8):
    _check_eight_vs_one(runs_s1_8, "s1")
    assert losses(runs_s1_8["s1_1"])[-1] < losses(runs_s1_8["s1_1"])[0]


# Slow: the 8-simulated-device Stage-2 subprocess intermittently stalled in an XLA CPU collective
# rendezvous on the loaded 2-core machine ("7 of 8 arrived"); it passed when run alone. Not root-caused.
@pytest.mark.slow
def test_eight_devices_equal_one_device_and_hold_a_quarter_stage2(runs):
    _check_eight_vs_one(runs, "s2")


def test_stage1_optimizer_state_is_adams_two_moments(setup):
    """Built as the program builds it: the opt state holds mu and nu of the trainable leaves, nothing of pi0.5."""
    from psr_train import step as step_lib

    from psr_jax import partition
    from psr_jax.psr_vla import PSRVLA

    config = cfg_lib.apply_overrides(cfg_lib.preset("sim_tiny", "stage1"), setup["sets"])
    abstract = PSRVLA(config.model).abstract_params()
    trainable, frozen = partition.split(abstract, "stage1")
    state = step_lib.abstract_state(trainable, config.optimizer.make(), jax.random.key_data(jax.random.key(0)))
    import optax

    nbytes = lambda t: sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(t))  # noqa: E731
    adam = [x for x in jax.tree.leaves(state.opt_state, is_leaf=lambda x: isinstance(x, optax.ScaleByAdamState))
            if isinstance(x, optax.ScaleByAdamState)]
    assert len(adam) == 1
    shapes = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype), t)  # noqa: E731
    assert shapes(adam[0].mu) == shapes(trainable) and shapes(adam[0].nu) == shapes(trainable)
    counters = [x for x in jax.tree.leaves(state.opt_state)
                if not any(x is y for y in [*jax.tree.leaves(adam[0].mu), *jax.tree.leaves(adam[0].nu)])]
    assert all(x.ndim == 0 for x in counters) and len(counters) <= 3, counters  # Adam's count (+ schedule's)
    assert nbytes(state.opt_state) == 2 * nbytes(trainable) + nbytes(counters)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(state.opt_state)]
    assert not any(k in p for p in paths for k in partition.PI05_KEYS)
    assert set(trainable) == {"psr_encoder", "psr_decoder"} and "PaliGemma" in frozen


def test_parameter_ema_is_the_hand_computed_recursion():
    """optimizer.ema_decay d: ema_0 = p_0 and ema_n+1 = d ema_n + (1 - d) p_n+1 over the parameters after each
    optimizer step (openpi's rule), checked against the recursion by hand for 4 steps of a quadratic loss;
    off (no EMA in the state) in sim_tiny, 0.99 (openpi's pi0.5 default) in the paper preset."""
    import jax.numpy as jnp
    from psr_train import step as step_lib

    from psr_jax import sharding as sh

    assert cfg_lib.preset("sim_tiny", "stage2").optimizer.ema_decay is None
    assert cfg_lib.preset("paper", "stage2").optimizer.ema_decay == 0.99
    d = 0.75
    opt = cfg_lib.OptimizerConfig(peak_lr=0.1, decay_lr=0.01, warmup_steps=1, decay_steps=10, ema_decay=d)
    mesh = sh.make_mesh(sh.MeshShape.parse(""))
    trainable = {"w": jnp.asarray([1.0, -2.0, 3.0], jnp.float32)}
    batch = {"x": jnp.asarray(np.linspace(-1, 1, 8 * 3, dtype=np.float32).reshape(8, 3))}

    def loss_fn(params, rng, b):
        return jnp.mean(jnp.sum(jnp.square(params["w"] - 2.0 * b["x"]), axis=-1)), {}

    optimizer = opt.make()
    rng = jax.random.key_data(jax.random.key(0))
    abs_state = step_lib.abstract_state(trainable, optimizer, rng, ema=True)
    shardings = step_lib.state_shardings(abs_state, mesh, 2**20)
    state = step_lib.init_state(trainable, optimizer, rng, shardings, ema=True)
    step = step_lib.make_train_step(loss_fn, optimizer, opt.schedule(), rng_impl="threefry2x32", mesh=mesh,
                                    state_sharding=shardings, frozen_sharding={},
                                    batch_sharding=sh.batch_shardings(batch, mesh), ema_decay=d)
    ema = np.asarray([1.0, -2.0, 3.0], np.float64)
    params_seen = []
    for _ in range(4):
        state, _ = step(state, {}, batch)
        p = np.asarray(state.trainable["w"], np.float64)
        params_seen.append(p)
        ema = d * ema + (1 - d) * p
        np.testing.assert_allclose(np.asarray(state.ema["w"]), ema, rtol=1e-6)
    assert not np.allclose(params_seen[-1], ema)  # the average lags the parameters
    assert step_lib.served_trainable(state) is state.ema


# ------------------------------------------------------------------------------------------ resume


def _wait_for(path: pathlib.Path, proc: subprocess.Popen, timeout: float = 600) -> None:
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, f"the run ended before {path} appeared:\n{proc.stdout.read()[-3000:]}"
        assert time.time() - t0 < timeout, f"{path} did not appear in {timeout} s"
        time.sleep(0.05)


@pytest.mark.slow
def test_kill_9_right_after_a_checkpoint_then_resume_gives_the_same_losses(setup, runs_one):
    out = setup["root"] / "killed"
    a = argv(setup, "stage1", out)
    proc = psr_subprocess(a, devices=1)
    _wait_for(out / "checkpoints" / "2" / "commit_success.txt", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (out / "checkpoints" / "2").is_dir()
    _finish(psr_subprocess(a, devices=1))
    assert losses(out) == losses(runs_one["s1_1"])


def _without_tokenizer(a: list[str]) -> list[str]:
    """argv without its --set data.tokenizer=... (the run trains its own on the prompts)."""
    out = []
    for i, x in enumerate(a):
        if x.startswith("data.tokenizer=") or (x == "--set" and i + 1 < len(a) and a[i + 1].startswith("data.tokenizer=")):
            continue
        out.append(x)
    return out


def test_stage1_resume_is_exact_and_a_test_model_trains_its_own_tokenizer(setup, runs_one, capsys):
    """Stage 1 stopped after 3 steps (its last checkpoint) and rerun to 5 gives the uninterrupted run's
    losses and encoder. Its pi0.5 (vocabulary 512, not PaliGemma's) may train its tokenizer on the prompts
    (no data.tokenizer): the rerun reuses the run's own; Stage 1 never reads the prompt."""
    from openpi_bridge.checkpoint import load_params

    out = setup["root"] / "s1_resumed"
    assert cli.main(_without_tokenizer(argv(setup, "stage1", out)) + ["--steps", "3"]) == 0
    assert "training a SentencePiece tokenizer" in capsys.readouterr().err
    tok = (out / "tokenizer.model").read_bytes()
    assert [p.name for p in sorted((out / "checkpoints").iterdir())] == ["2", "3"]
    assert cli.main(_without_tokenizer(argv(setup, "stage1", out))) == 0
    assert "resumed from" in capsys.readouterr().err and (out / "tokenizer.model").read_bytes() == tok
    assert losses(out) == losses(runs_one["s1_1"])
    a, b = load_params(out / "psr_params"), load_params(runs_one["s1_1"] / "psr_params")
    jax.tree.map(np.testing.assert_array_equal, a, b)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_two_processes(setup, stage: str, out: pathlib.Path, *extra: str) -> None:
    """`psr train STAGE` as 2 processes x 4 simulated devices (jax.distributed on a free localhost port)."""
    port = _free_port()
    procs = [psr_subprocess(argv(setup, stage, out, *extra, "--coordinator", f"127.0.0.1:{port}",
                                 "--num-processes", "2", "--process-id", str(i)), devices=4)
             for i in range(2)]
    for p in procs:
        _finish(p, timeout=2400)  # 4 device threads per process: 10+ min on the loaded 2-core machine


@pytest.mark.slow
def test_two_processes_of_four_devices_equal_one_process_of_eight(setup, runs_s1_8):
    """Stage 1 (the stage whose 8-device run is in the default suite) as 2 processes x 4 devices."""
    out = setup["root"] / "two_processes"
    run_two_processes(setup, "stage1", out, "--mesh", "batch=2,fsdp=4")
    np.testing.assert_allclose(losses(out), losses(runs_s1_8["s1_8"]), rtol=1e-5)


def _infer_chunks(policy_dir: pathlib.Path, episode, steps: int = 3, **load) -> list[np.ndarray]:
    from psr_train.policy import load_policy

    policy = load_policy(policy_dir, **load)
    return [policy.infer(episode.observation_at(t))["actions"] for t in range(steps)]


@pytest.mark.slow
def test_two_processes_write_the_stage2_policy_and_the_run_resumes_in_one_process(setup, run_s2_1):
    """Multi-host Stage 2: 2 processes x 4 devices (every device on fsdp) write policy/ together (each
    process its shards), and its `infer` equals the 1-device run's; the same run, cut back to its step-4
    checkpoint, resumes in this one process on 1 device (the loader position is global) and ends where
    the 2-process run ended."""
    from psr_jax.data.rlds import HELDOUT

    out = setup["root"] / "two_processes_s2"
    run_two_processes(setup, "stage2", out)
    result = json.loads((out / "result.json").read_text())
    assert result["policy"] == str(out / "policy") and result["sharding"]["fsdp"] == 8
    np.testing.assert_allclose(losses(out), losses(run_s2_1), rtol=1e-5)
    episode = setup["ds"].episode(HELDOUT, 0)
    one = _infer_chunks(run_s2_1 / "policy", episode)
    two = _infer_chunks(out / "policy", episode)
    for a, b in zip(one, two, strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-5)

    resumed = setup["root"] / "two_then_one"
    shutil.copytree(out, resumed)
    shutil.rmtree(resumed / "checkpoints" / str(STEPS))
    shutil.rmtree(resumed / "policy")
    assert cli.main(argv(setup, "stage2", resumed)) == 0
    assert len(losses(resumed)) == STEPS
    np.testing.assert_allclose(losses(resumed), losses(out), rtol=1e-5)
    for a, b in zip(two, _infer_chunks(resumed / "policy", episode), strict=True):
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------------------ errors


def _snapshot(d: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def _one_line_error(capsys, argv_: list[str], *needles: str) -> str:
    capsys.readouterr()
    assert cli.main(argv_) == 2
    text = capsys.readouterr().err
    # The error is the last line (status lines of the start may precede it), with no traceback.
    err = text.strip().splitlines()
    assert "Traceback" not in text and err[-1].startswith("psr train stage1: "), text[-2000:]
    for n in needles:
        assert n in err[-1], err[-1]
    return err[-1]


def test_config_mismatch_and_corrupt_checkpoint_are_one_line_errors_that_change_nothing(setup, runs_one, capsys,
                                                                                         tmp_path):
    run = tmp_path / "run"
    shutil.copytree(runs_one["s1_1"], run)
    before = _snapshot(run)
    _one_line_error(capsys, argv(setup, "stage1", run, "--set", "optimizer.peak_lr=0.5"), "optimizer.peak_lr",
                    "differs")
    assert _snapshot(run) == before
    state = run / "checkpoints" / str(STEPS) / "state"
    for f in state.rglob("*"):
        if f.is_file() and "d" in f.parent.name:  # the array data files
            f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 3])
    before = _snapshot(run)
    _one_line_error(capsys, argv(setup, "stage1", run, "--steps", str(STEPS + 1)), str(run / "checkpoints"))
    assert _snapshot(run) == before


def test_a_paligemma_vocabulary_requires_data_tokenizer(setup, capsys, tmp_path):
    """A pi0.5 whose embedding is PaliGemma's 257k vocabulary (the paper preset: a real openpi checkpoint)
    needs PaliGemma's tokenizer: one line naming data.tokenizer, exit 2, nothing written. A test model with
    its own vocabulary (the embedded fixture, sim_tiny) may train one on the prompts."""
    assert cfg_lib.preset("paper", "stage1").requires_tokenizer and cfg_lib.preset("paper", "stage2").requires_tokenizer
    assert not cfg_lib.preset("sim_tiny", "stage1").requires_tokenizer
    out = tmp_path / "paper_run"
    _one_line_error(capsys, ["train", "stage1", "--preset", "paper", "--data", str(setup["data"]), "--pi05",
                             str(setup["pi05"]), "--out", str(out)], "data.tokenizer is required",
                    "paligemma_tokenizer.model")
    assert not out.exists()


def test_bad_inputs_are_one_line_errors(setup, capsys, tmp_path):
    from psr_jax.data.rlds import write_dataset
    from psr_jax.data.synthetic import synthetic_episode

    one_cam = ("base_0_rgb",)
    no_cams = write_dataset(tmp_path / "no_cams", [synthetic_episode("plug_insertion", s, 30, joint_dim=14,
                                                                     cameras=one_cam) for s in range(4)],
                            name="no_cams", heldout_fraction=0.25)
    # A camera the dataset lacks is masked in every window (issue 11), not an error: the check accepts it.
    from psr_train import config as cfg_lib
    from psr_train.run import _check_dataset

    assert _check_dataset(no_cams, cfg_lib.preset("sim_tiny", "stage1")).spec.cameras == one_cam
    _one_line_error(capsys, argv(setup, "stage1", tmp_path / "r2", "--data", str(tmp_path / "nothing")),
                    "no such directory")
    # Fewer data channels than the model's are padded and masked; more than the model's is an error.
    _one_line_error(capsys, argv(setup, "stage1", tmp_path / "r3", "--set", "psr.effort_channels=8"),
                    "psr.effort_channels=14")
    _one_line_error(capsys, argv(setup, "stage1", tmp_path / "r4", "--mesh", "batch=3"), "does not fit")
    assert not any((tmp_path / f"r{i}").exists() for i in range(1, 5))
    assert (FIXTURES / "openpi_pi05_tiny_a" / "params").is_dir()
