"""What clusters need of `psr train` (docs/clusters.md): `--distributed auto` and a clean stop on SIGTERM.

    auto, no cluster       one line naming what was not found, exit 2 (nothing initialized)
    auto under SLURM       two processes with SLURM's variables (as srun sets them) find each other through
                           jax.distributed.initialize() with no arguments: 2 processes, 4 devices
    auto, two processes    psr train stage1 as 2 x 4 devices under SLURM's variables equals the 8-device
                           run of tests/test_train.py (slow, as its explicit-flag twin there)
    SIGTERM, the loop      the training loop on a stand-in step: a SIGTERM during step 3 stops it after step 3,
                           whose checkpoint is written and waited for, and raises Preempted (fast)
    SIGTERM, psr train     a Stage-1 run sent SIGTERM while it compiles stops after step 1 with a checkpoint,
                           exit 143; rerun, it resumes and gives the uninterrupted run's losses (slow: two runs)
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest
from psr_eval.programs import cli
from test_train import _finish, argv, losses, psr_subprocess, subprocess_env

SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID",
              "OMPI_MCA_orte_hnp_uri", "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def _slurm_port() -> int:
    """A free port of the range jax's SLURM detection derives from the job id (61440 + id % 4096)."""
    for port in range(61440 + os.getpid() % 2000, 65536):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port in 61440-65535")


def _slurm_env(devices: int, port: int, rank: int, tasks: int = 2) -> dict[str, str]:
    env = {k: v for k, v in subprocess_env(devices).items() if k not in SLURM_VARS}
    env.update(SLURM_JOB_ID=str(port - 61440), SLURM_STEP_NODELIST="localhost", SLURM_NTASKS=str(tasks),
               SLURM_PROCID=str(rank), SLURM_LOCALID=str(rank), JAX_PLATFORMS="cpu")
    return env


def test_distributed_auto_without_a_cluster_is_one_line_and_exit_2(small_training, tmp_path, capsys, monkeypatch):
    for var in SLURM_VARS:
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    rc = cli.main(argv(small_training, "stage1", tmp_path / "run", "--distributed", "auto"))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("psr train stage1: --distributed auto: no cluster found (") and "SLURM" in err[0]
    assert not (tmp_path / "run").exists()


def test_distributed_auto_finds_a_slurm_job():
    """jax.distributed.initialize() with no arguments, from SLURM's variables alone (psr train's own call)."""
    port = _slurm_port()
    code = ("import argparse, jax\nfrom psr_train.run import _distributed\n"
            "_distributed(argparse.Namespace(distributed='auto', coordinator=None, num_processes=None, process_id=None))\n"
            "print('AUTO', jax.process_index(), jax.process_count(), jax.device_count(), flush=True)\n"
            "jax.distributed.shutdown()\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=_slurm_env(2, port, rank), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for rank in range(2)]
    outs = [_finish(p, timeout=300) for p in procs]
    rows = sorted(line.split()[1:] for out in outs for line in out.splitlines() if line.startswith("AUTO"))
    assert rows == [["0", "2", "4"], ["1", "2", "4"]], outs


@pytest.mark.slow
def test_two_processes_under_slurm_with_distributed_auto_equal_one_process_of_eight(small_training, tmp_path):
    """test_train.py's two-process Stage 1 (explicit flags there), with --distributed auto under SLURM's variables."""
    port = _slurm_port()
    out = tmp_path / "auto"
    a = argv(small_training, "stage1", out, "--mesh", "batch=2,fsdp=4", "--distributed", "auto")
    code = ("import sys, json; from psr_eval.programs.cli import main\n"
            f"sys.exit(main(json.loads({repr(__import__('json').dumps(a))})))\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], env=_slurm_env(4, port, rank), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True) for rank in range(2)]
    for p in procs:
        _finish(p, timeout=2400)
    ref = tmp_path / "eight"
    _finish(psr_subprocess(argv(small_training, "stage1", ref, "--mesh", "batch=2,fsdp=4"), devices=8))
    np.testing.assert_allclose(losses(out), losses(ref), rtol=1e-5)


class _Saves:
    """The checkpoint manager's calls the loop makes, recorded."""

    def __init__(self):
        self.saved, self.waits = [], 0

    def save(self, step, state, loader_state, config):
        self.saved.append((step, int(state.step), dict(loader_state)))

    def wait(self):
        self.waits += 1

    def latest_step(self):
        return self.saved[-1][0] if self.saved else None


class _Loader:
    def __init__(self):
        self.n = 0

    def __next__(self):
        self.n += 1
        return {"x": np.float32(self.n)}

    def state(self):
        return {"epoch": 0, "batch": self.n}


class _Log:
    def __init__(self):
        self.rows = []

    def write(self, row):
        self.rows.append(row)


def test_sigterm_stops_the_loop_after_the_step_in_flight_with_its_checkpoint():
    import jax.numpy as jnp
    from psr_train import config as cfg_lib
    from psr_train import loop
    from psr_train.step import TrainState

    config = cfg_lib.preset("sim_tiny", "stage1").replace(steps=10, save_every=4, log_every=1, eval_every=0)

    def step(state, frozen, batch):  # SIGTERM arrives while step 3 runs
        if int(state.step) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
        return state.replace(step=state.step + 1), {"loss": jnp.float32(1.0), "grad_norm": jnp.float32(1.0),
                                                     "learning_rate": jnp.float32(0.1)}

    state = TrainState(step=jnp.zeros((), jnp.int32), trainable={}, opt_state=(), rng=jnp.zeros((2,), jnp.uint32))
    saves, loader, log = _Saves(), _Loader(), _Log()
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(loop.Preempted, match="stopped after step 3, checkpoint written"):
        loop.train_loop(config, state, step=step, frozen={}, loader=loader, ckpts=saves, run_eval=None,
                        metrics_log=log, resume_step=None, title="Stage-1", log=lambda s: None, main=False)
    assert saves.saved == [(3, 3, {"epoch": 0, "batch": 3})] and saves.waits >= 1
    assert [r["step"] for r in log.rows] == [1, 2, 3] and loader.n == 3
    assert signal.getsignal(signal.SIGTERM) is before  # the loop's handler is gone with it


@pytest.mark.slow
def test_sigterm_checkpoints_and_the_rerun_resumes_with_the_same_losses(small_training, small_stage1_run, tmp_path):
    """SIGTERM while the step compiles (the handler is in place by then): the run finishes step 1, writes its
    checkpoint (save_every is 2: this one is the preemption's), exits 143 with one line; the same command
    resumes from step 1 and its losses are the uninterrupted run's, step for step."""
    out = tmp_path / "preempted"
    a = argv(small_training, "stage1", out)
    proc = subprocess.Popen([sys.executable, "-u", "-c", "import sys, json; from psr_eval.programs.cli import main\n"
                             f"sys.exit(main(json.loads({repr(__import__('json').dumps(a))})))\n"],
                            env=subprocess_env(1), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if "compiling the Stage-1 step ..." in line:
            proc.send_signal(signal.SIGTERM)
            break
    rest, _ = proc.communicate(timeout=600)
    text = "".join(seen) + rest
    assert proc.returncode == 143, text[-3000:]
    assert "psr train stage1: SIGTERM: stopped after step 1, checkpoint written" in text
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["1"]
    assert len(losses(out)) == 1
    assert cli.main(a) == 0  # the same command, in this process (the compile cache holds the step)
    assert losses(out) == losses(small_stage1_run)
