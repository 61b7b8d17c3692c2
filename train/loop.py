"""The training loop of `psr train` (psr_train.run builds what it runs): from the restored or fresh state to
the run's last step, one compiled step per batch.

    every step            the compiled step on the loader's next global batch
    every log_every       a metrics.jsonl row (loss, grad_norm, learning_rate, steps_per_s, ...), the bar;
                          a loss or gradient norm that is not finite stops the run (DivergedError)
    every eval_every      a held-out evaluation (an `eval/` row)
    every save_every      a checkpoint (psr_train.checkpoints)
    at step 0 / the end   a held-out evaluation (at the end only when the run took a step or started at 0),
                          and the last step's checkpoint unless one holds it already
    on SIGTERM            (a scheduler's preemption notice) the step in flight finishes, its checkpoint is
                          written and waited for, and the loop raises `Preempted`: `psr train` prints one line
                          and exits 143 (128 + SIGTERM); the same command resumes from that step, with the
                          losses of a run never stopped. Several processes agree on the step through JAX's
                          preemption service (`multihost_utils.reached_preemption_sync_point`), which catches
                          SIGTERM itself; one process catches it here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from openpi_bridge.errors import ExpectedError


class DivergedError(ExpectedError, ValueError):
    """The loss or the gradient norm became NaN or infinite (one line naming the step)."""


class Preempted(Exception):  # noqa: N818 (a stop, not an error)
    """SIGTERM stopped the run after `step`, whose checkpoint is written."""

    def __init__(self, step: int):
        super().__init__(f"SIGTERM: stopped after step {step}, checkpoint written; rerun the same command to resume")
        self.step = step


class StopNotice:
    """Whether a preemption notice (SIGTERM) has come: checked once per step, at the step boundary."""

    def __init__(self):
        self._flag = threading.Event()
        self._previous = None
        self._multi = False

    @contextlib.contextmanager
    def installed(self):
        import jax

        self._multi = jax.process_count() > 1
        # One process: our handler (the main thread only can set one). Several: JAX's preemption service
        # catches SIGTERM and tells every process the same step to stop at.
        own = not self._multi and threading.current_thread() is threading.main_thread()
        if own:
            self._previous = signal.signal(signal.SIGTERM, lambda signum, frame: self._flag.set())
        try:
            yield self
        finally:
            if own:
                signal.signal(signal.SIGTERM, self._previous)

    def stop_at(self, step: int) -> bool:
        if self._multi:
            from jax.experimental import multihost_utils

            try:
                return bool(multihost_utils.reached_preemption_sync_point(step))
            except RuntimeError:  # jax.distributed without the preemption service
                return False
        return self._flag.is_set()


@dataclasses.dataclass(frozen=True)
class LoopEnd:
    """Where the loop stopped."""

    state: Any  # the last TrainState
    steps: int  # its step
    last: dict[str, Any]  # the last metrics.jsonl row of the loop ({} when this run logged none)
    first_loss: float | None  # the loss of the first row this run logged
    heldout: dict[str, float]  # the last held-out evaluation ({}: none ran, or no held-out batches)


def train_loop(config: Any, state: Any, *, step: Any, frozen: Any, loader: Any, ckpts: Any,
               run_eval: Callable[[Any], dict[str, float]] | None, metrics_log: Any, resume_step: int | None,
               title: str, log: Callable[[str], None], main: bool, notice: StopNotice | None = None) -> LoopEnd:
    """Runs `step` (compiled: (state, frozen, batch) -> (state, metrics)) from the state's step to
    `config.steps` on the schedule of the module docstring; returns the end of the run. `notice`: an
    installed StopNotice (`psr train` installs it before it compiles, so a SIGTERM during the compile stops
    the run after its first step); None: one installed for the loop."""
    import jax
    from psr_train import logs

    first_eval = [True]

    def evaluate_now(st, at: int) -> dict[str, float]:
        if run_eval is None:
            return {}
        if first_eval[0]:
            with logs.announce(f"compiling the {title} held-out evaluation", log):
                row = run_eval(st)
            first_eval[0] = False
        else:
            row = run_eval(st)
        metrics_log.write({"step": at, **row})
        return row

    # Several CPU devices in one process: orbax's background write and the next step's all-reduces were seen
    # to deadlock (one device thread missing from the rendezvous), so the save completes before the next step.
    cpu_collectives = jax.default_backend() == "cpu" and jax.local_device_count() > 1
    start = int(resume_step or 0)
    last_eval: dict[str, float] = {}
    if start == 0:
        last_eval = evaluate_now(state, 0)
        log("held-out before training: " + format_heldout(last_eval))
    progress = logs.Progress(config.steps, start, f"{config.stage}", enabled=main)
    with contextlib.ExitStack() as stack:
        if notice is None:
            notice = stack.enter_context(StopNotice().installed())
        return _run_steps(config, state, step=step, frozen=frozen, loader=loader, ckpts=ckpts, metrics_log=metrics_log,
                          resume_step=resume_step, log=log, progress=progress, start=start, last_eval=last_eval,
                          evaluate_now=evaluate_now, cpu_collectives=cpu_collectives, notice=notice)


def _run_steps(config: Any, state: Any, *, step: Any, frozen: Any, loader: Any, ckpts: Any, metrics_log: Any,
               resume_step: int | None, log: Callable[[str], None], progress: Any, start: int,
               last_eval: dict[str, float], evaluate_now: Callable[[Any, int], dict[str, float]],
               cpu_collectives: bool, notice: StopNotice) -> LoopEnd:
    import jax
    from psr_train import logs

    last: dict[str, Any] = {}
    t_last, n_since = time.perf_counter(), 0
    steps_per_s = float("nan")
    first_loss = None
    try:
        for n in range(start, config.steps):
            batch = next(loader)
            state, metrics = step(state, frozen, batch)
            n_since += 1
            at = n + 1
            if at % config.log_every == 0 or at == config.steps:
                host = jax.device_get(metrics)
                now = time.perf_counter()
                steps_per_s = n_since / max(now - t_last, 1e-9)
                t_last, n_since = now, 0
                for key in ("loss", "grad_norm"):
                    if not math.isfinite(float(host[key])):
                        raise DivergedError(f"{key} became {float(host[key])} at step {at}; lower "
                                            f"optimizer.peak_lr or check the data")
                row = logs.metrics_row(at, host, steps_per_s=steps_per_s)
                metrics_log.write(row)
                last = row
                first_loss = row["loss"] if first_loss is None else first_loss
                progress.update(at, float(host["loss"]), float(host["learning_rate"]), steps_per_s)
            if config.eval_every and at % config.eval_every == 0 and at != config.steps:
                last_eval = evaluate_now(state, at)
                progress.write(f"step {at} held-out: " + format_heldout(last_eval))
            if config.save_every and at % config.save_every == 0 and at != config.steps:
                # The step's collectives finish before orbax copies the state to the host: with simulated CPU
                # devices an in-flight all-reduce and the copy can otherwise starve each other's threads.
                jax.block_until_ready(state)
                ckpts.save(at, state, loader.state(), config.to_dict())
                if cpu_collectives:  # see above
                    ckpts.wait()
            if at != config.steps and notice.stop_at(at):
                # Preemption: this step's state is checkpointed (unless save_every just did) and waited
                # for, so the rerun resumes here; the loader's position goes with it (the same batches).
                if ckpts.latest_step() != at:
                    jax.block_until_ready(state)
                    ckpts.save(at, state, loader.state(), config.to_dict())
                ckpts.wait()
                progress.close()
                raise Preempted(at)
        progress.close()
        end = int(state.step)
        if end > start or resume_step is None:
            last_eval = evaluate_now(state, end)
        if ckpts.latest_step() != end:
            jax.block_until_ready(state)
            ckpts.save(end, state, loader.state(), config.to_dict())
        ckpts.wait()
        log(f"held-out after {end} steps: " + format_heldout(last_eval))
    finally:
        progress.close()
    return LoopEnd(state=state, steps=end, last=last, first_loss=first_loss, heldout=last_eval)


def format_heldout(row: Mapping[str, float]) -> str:
    """One line of a held-out row: Stage 2's action errors against the zero action, or Stage 1's errors
    per stream against persistence."""
    if not row:
        return "(no held-out evaluation: data.eval_batches=0)"
    if "eval/action_mse" in row:
        if not row.get("eval/count"):
            return "(no unmasked action in the held-out batches)"
        return (f"action MSE {row['eval/action_mse']:.4f} L1 {row['eval/action_l1']:.4f} (zero action MSE "
                f"{row['eval/zero_action_mse']:.4f} L1 {row['eval/zero_action_l1']:.4f})")
    parts = []
    for k in ("ft", "effort", "displacement"):
        if row.get(f"eval/{k}/count") == 0:  # a stream the dataset lacks: masked, no error to show
            parts.append(f"{k} masked")
        elif f"eval/{k}/mse" in row:
            parts.append(f"{k} {row[f'eval/{k}/mse']:.4f} (persistence {row[f'eval/{k}/persistence_mse']:.4f})")
    return "MSE " + ", ".join(parts)
