"""What every Stage-2 method shares: pi0.5 plus (optionally) a head on the action expert's output.

A method is a frozen dataclass with the interface `PSRVLA` has for Stage 2 and serving, so training,
serving, evaluation and rollout run one code path whatever the method:

    init(rng, pi05_params=None) -> params        abstract_params() -> ShapeDtypeStructs
    stage2_loss(params, rng, obs, sensors, actions, *, train=False) -> loss [B, S]
    stage2_loss_and_metrics(...)                 -> (loss [B, S], {name: scalar or [e]})
    velocity(params, obs, sensors, x_t, time)    -> v_t [B, S, A]
    sample_actions(params, rng, obs, sensors, *, num_steps=10, noise=None) -> actions [B, S, A]
    config, name, num_params()

`OutputHeadMethod` is the common body of the baselines that condition pi0.5 through
`openpi_bridge.pi05`'s generic action-expert output hook: a subclass defines its parameter key, how to
initialise its head, and `output_hook_factory(params, sensors, sink)`. The factory runs once per pi0.5
call (in sampling on the prefix pass, before the flow loop), so whatever the head derives from the
prefix and the sensors is computed once per request; the hook it returns runs at every flow step.

Router diagnostics reach the caller through `sink`, a dict the factory fills while the loss is traced
(the hook runs outside any inner transformation of pi0.5, in the caller's trace). A head that has an
auxiliary routing loss puts it at `sink["route_loss"]`; the per-(B, S) loss then carries
`route_loss_weight * route_loss` on every element, so its mean is L_flow + lambda L_route.

No einsums here; shape letters: B batch, S action tokens, A action dims, h history frames.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from openpi_bridge.config import Pi05Config
from openpi_bridge.observation import Observation, validate_observation
from openpi_bridge.pi05 import OutputHookFactory, Pi05
from psr_jax import partition
from psr_jax.psr_vla import validate_sensors  # the one sensor check, shared with PSR-VLA

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class SensorSpec:
    """The sensor history a method reads (the fields of `psr_jax.psr_vla.SensorHistory`)."""

    history: int  # h frames
    ft_channels: int  # C_ft (two 6-axis wrist sensors in the paper: 12)
    effort_channels: int  # C_eff (20 in the paper)
    action_dim: int  # A: joint state is padded to the action dimension with a mask

    @classmethod
    def of(cls, psr_config: Any) -> SensorSpec:
        """The spec of a `PSRConfig` (so a baseline reads exactly the batches PSR-VLA reads)."""
        c = psr_config
        return cls(history=c.history, ft_channels=c.ft_channels, effort_channels=c.effort_channels, action_dim=c.action_dim)


def validate_method_inputs(pi05: Pi05Config, sensors_spec: SensorSpec | None, obs: Observation, sensors: Any) -> None:
    """Observation always; the sensor history (shapes, dtypes, finiteness) when the method reads one."""
    validate_observation(obs, pi05)
    if sensors_spec is not None:
        validate_sensors(sensors, sensors_spec, obs.batch_size)


def count_params(tree: Any) -> int:
    """Number of scalars in a tree of arrays or ShapeDtypeStructs."""
    return int(sum(np.prod(x.shape, dtype=np.int64) for x in jax.tree.leaves(tree)))


def _accepts_train(fn: Any) -> bool:
    import inspect

    try:
        return "train" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def stage2_loss_and_metrics(
    model: Any, params: Params, rng: jax.Array, obs: Observation, sensors: Any, actions: jax.Array, *, train: bool = False
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(loss [B, S], metrics) of any method: its own `stage2_loss_and_metrics` (every method here has one),
    else `stage2_loss` with `flow_mse`."""
    if hasattr(model, "stage2_loss_and_metrics"):
        return model.stage2_loss_and_metrics(params, rng, obs, sensors, actions, train=train)
    kwargs = {"train": train} if _accepts_train(model.stage2_loss) else {}
    if train and not kwargs:
        raise TypeError(f"{type(model).__name__}.stage2_loss does not take train=; it cannot train with augmentation")
    per_step = model.stage2_loss(params, rng, obs, sensors, actions, **kwargs)
    return per_step, {"flow_mse": jnp.mean(per_step)}


@dataclasses.dataclass(frozen=True)
class OutputHeadMethod:
    """pi0.5 whose action-expert output passes through a method-specific head (see module docstring)."""

    config: Any  # a frozen dataclass with `.pi05: Pi05Config` and `.sensors: SensorSpec | None`
    remat: bool = True

    name: ClassVar[str] = ""
    key: ClassVar[str | None] = None  # the method's top-level parameter key (None: pi0.5 only)
    route_loss_weight: ClassVar[float] = 0.0

    @functools.cached_property
    def pi05(self) -> Pi05:
        return Pi05(self.config.pi05, remat=self.remat)

    # ---- parameters ----

    def init_head(self, rng: jax.Array) -> Params:
        raise NotImplementedError

    def init(self, rng: jax.Array, pi05_params: Params | None = None) -> Params:
        """The method's parameters on top of `pi05_params` (a loaded openpi checkpoint) or a fresh pi0.5."""
        k_pi, k_head = jax.random.split(rng)
        base = self.pi05.init(k_pi) if pi05_params is None else dict(pi05_params)
        unknown = sorted(set(base) - set(partition.PI05_KEYS))
        if unknown:
            raise ValueError(f"pi05_params has keys that are not pi0.5's: {unknown}")
        return base if self.key is None else {**base, self.key: self.init_head(k_head)}

    def abstract_params(self) -> Params:
        return jax.eval_shape(self.init, jax.random.key(0))

    def num_params(self) -> dict[str, int]:
        """{"pi05": n, <key>: n, "total": n} from shapes only (nothing allocated)."""
        tree = self.abstract_params()
        out = {"pi05": count_params({k: tree[k] for k in partition.PI05_KEYS})}
        if self.key is not None:
            out[self.key] = count_params(tree[self.key])
        out["total"] = count_params(tree)
        return out

    # ---- the head ----

    def output_hook_factory(self, params: Params, sensors: Any, sink: dict[str, Any] | None) -> OutputHookFactory | None:
        return None

    def _validate(self, obs: Observation, sensors: Any) -> None:
        validate_method_inputs(self.config.pi05, self.config.sensors, obs, sensors)

    # ---- Stage 2 and inference ----

    def stage2_loss_and_metrics(
        self,
        params: Params,
        rng: jax.Array,
        obs: Observation,
        sensors: Any,
        actions: Float[Array, "B S A"],
        *,
        train: bool = False,
    ) -> tuple[Float[Array, "B S"], dict[str, jax.Array]]:
        """pi0.5's flow-matching loss (openpi's noise/time draws from `rng`) through the method's head."""
        self._validate(obs, sensors)
        sink: dict[str, Any] = {}
        flow = self.pi05.compute_loss(
            params, rng, obs, actions, train=train, output_hook_factory=self.output_hook_factory(params, sensors, sink)
        )
        metrics = {"flow_mse": jnp.mean(flow)}
        route_loss = sink.pop("route_loss", None)
        if route_loss is not None:
            metrics["route_loss"] = route_loss
            flow = flow + self.route_loss_weight * route_loss
        metrics.update(sink)
        return flow, metrics

    def stage2_loss(
        self,
        params: Params,
        rng: jax.Array,
        obs: Observation,
        sensors: Any,
        actions: Float[Array, "B S A"],
        *,
        train: bool = False,
    ) -> Float[Array, "B S"]:
        return self.stage2_loss_and_metrics(params, rng, obs, sensors, actions, train=train)[0]

    def velocity(
        self, params: Params, obs: Observation, sensors: Any, x_t: Float[Array, "B S A"], time: Float[Array, " B"]
    ) -> Float[Array, "B S A"]:
        self._validate(obs, sensors)
        return self.pi05.velocity(params, obs, x_t, time, output_hook_factory=self.output_hook_factory(params, sensors, None))

    def sample_actions(
        self,
        params: Params,
        rng: jax.Array,
        obs: Observation,
        sensors: Any,
        *,
        num_steps: int = 10,
        noise: Float[Array, "B S A"] | None = None,
    ) -> Float[Array, "B S A"]:
        """Euler flow with the prefix KV cache; the head's per-request part is computed once, before the loop."""
        self._validate(obs, sensors)
        return self.pi05.sample_actions(
            params, rng, obs, num_steps=num_steps, noise=noise,
            output_hook_factory=self.output_hook_factory(params, sensors, None),
        )


def record(sink: dict[str, Any] | None, prefix: str, values: Mapping[str, jax.Array]) -> None:
    """Put `values` into `sink` under `prefix/` (no-op without a sink: serving keeps no diagnostics)."""
    if sink is not None:
        sink.update({f"{prefix}/{k}": v for k, v in values.items()})
