"""`psr parity FIXTURE_DIR --model psr_vla`: a fresh PSR-VLA on a fixture's pi0.5 weights is pi0.5.

Contract 2 of ARCHITECTURE.md: every injection output projection starts at zero, so PSR-VLA built on a
loaded openpi checkpoint (tiny PSR preset, a random but seeded sensor history) must reproduce the
fixture's pi0.5 references `v_t`, `sample_actions` and `sample_actions_num_steps_1` to 1e-5 relative.
Then the injection output projections are perturbed and the same outputs must move (by more than
`MIN_CHANGE` relative): this proves the identity is not a disconnected encoder.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from openpi_bridge.checkpoint import load_params
from openpi_bridge.parity import TOLERANCE, ParityReport, Row, compare, load_fixture
from psr_jax.psr_vla import PSRVLA, SensorHistory, tiny_config_for

OUTPUTS: tuple[str, ...] = ("v_t", "sample_actions", "sample_actions_num_steps_1")
MIN_CHANGE = 1e-3  # relative change the perturbed injections must cause in every output
SENSOR_SEED = 0


def random_sensors(model: PSRVLA, batch: int, seed: int = SENSOR_SEED) -> SensorHistory:
    """A seeded sensor history of the PSR config's shapes, with the oldest frame of item 0 masked."""
    c = model.config.psr
    rng = np.random.default_rng(seed)
    history_mask = np.ones((batch, c.history), bool)
    history_mask[0, 0] = False
    return SensorHistory(
        ft_history=rng.standard_normal((batch, c.history, c.ft_channels)).astype(np.float32),
        joint_state_history=rng.standard_normal((batch, c.history, c.action_dim)).astype(np.float32),
        joint_effort_history=rng.standard_normal((batch, c.history, c.effort_channels)).astype(np.float32),
        history_mask=history_mask,
        joint_mask=np.ones((batch, c.action_dim), bool),
    )


def perturb_injection(params: dict[str, Any], seed: int = 1, scale: float = 0.1) -> dict[str, Any]:
    """Copy of `params` with every injection output projection drawn from N(0, scale²)."""
    out_proj = params["psr_injection"]["out_proj"]
    noise = scale * jax.random.normal(jax.random.key(seed), out_proj.shape, out_proj.dtype)
    return {**params, "psr_injection": {**params["psr_injection"], "out_proj": noise}}


@dataclasses.dataclass(frozen=True)
class ChangeRow:
    name: str
    max_abs: float
    max_rel: float
    minimum: float = MIN_CHANGE

    @property
    def passed(self) -> bool:
        return math.isfinite(self.max_rel) and self.max_rel >= self.minimum


@dataclasses.dataclass(frozen=True)
class VLAParityReport:
    identity: ParityReport
    changes: tuple[ChangeRow, ...]

    @property
    def passed(self) -> bool:
        return self.identity.passed and all(r.passed for r in self.changes)

    def to_json(self) -> dict[str, Any]:
        out = self.identity.to_json()
        out["model"] = "psr_vla"
        out["perturbed"] = {r.name: {"max_abs": r.max_abs, "max_rel": r.max_rel, "changed": r.passed} for r in self.changes}
        out["passed"] = self.passed
        return out

    def format_table(self) -> str:
        lines = ["PSR-VLA at init vs the fixture's pi0.5 references", self.identity.format_table(), ""]
        lines.append(f"perturbed injection output projections (must change by >= {MIN_CHANGE:.0e} relative)")
        for r in self.changes:
            lines.append(f"{r.name:<28}  change {r.max_abs:10.3e}  rel {r.max_rel:10.3e}  {'ok' if r.passed else 'FAIL'}")
        lines.append("PASSED" if self.passed else "FAILED")
        return "\n".join(lines)


def make_output_fn(model: PSRVLA, *, num_steps: int):
    def outputs(params, obs, sensors, x_t, time, noise, rng):
        return {
            "v_t": model.velocity(params, obs, sensors, x_t, time),
            "sample_actions": model.sample_actions(params, rng, obs, sensors, num_steps=num_steps, noise=noise),
            "sample_actions_num_steps_1": model.sample_actions(params, rng, obs, sensors, num_steps=1, noise=noise),
        }

    return jax.jit(outputs)


def run_vla_parity(fixture_dir: str | pathlib.Path) -> VLAParityReport:
    fx = load_fixture(fixture_dir)
    ref = fx.reference
    model = PSRVLA(tiny_config_for(fx.config))
    pi05_params = load_params(fx.root / "params", model.pi05.abstract_params(), dtype=jnp.float32)
    params = model.init(jax.random.key(0), pi05_params)
    obs = fx.observation()
    sensors = random_sensors(model, obs.batch_size)
    fn = make_output_fn(model, num_steps=fx.num_steps)
    args = (obs, sensors, ref["x_t"], ref["time"], ref["noise"], jax.random.key(0))
    ours = jax.device_get(fn(params, *args))
    rows: list[Row] = [compare(n, ours[n], ref[n], TOLERANCE) for n in OUTPUTS if n in ref]
    skipped = tuple(n for n in OUTPUTS if n not in ref)
    identity = ParityReport(fixture=str(fx.root), rows=tuple(rows), skipped=skipped)

    bumped = jax.device_get(fn(perturb_injection(params), *args))
    changes = []
    for n in OUTPUTS:
        delta = float(np.max(np.abs(np.asarray(bumped[n], np.float64) - np.asarray(ours[n], np.float64))))
        scale = float(np.max(np.abs(np.asarray(ours[n], np.float64))))
        changes.append(ChangeRow(f"perturbed/{n}", delta, delta / scale if scale > 0 else math.inf))
    return VLAParityReport(identity=identity, changes=tuple(changes))
