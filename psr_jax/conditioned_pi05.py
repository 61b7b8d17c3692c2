"""pi0.5 conditioned through its hooks: the Stage-2 and sampling glue PSR-VLA and every baseline share.

PSR-VLA (`psr_vla.PSRVLA`, Eq. (3) through `hook_factory`/`hook_layers`) and the baselines of
`psr_jax.methods` (the action-expert output hook `output_hook_factory`) differ only in what they add to
pi0.5 and how they check their inputs. Everything else is one implementation, here:

    init(rng, pi05_params=None) -> params        abstract_params() -> ShapeDtypeStructs
    stage2_loss(params, rng, obs, sensors, actions, *, train=False) -> loss [B, S]
    stage2_loss_and_metrics(...)                 -> (loss [B, S], {name: scalar or [e]})
    velocity(params, obs, sensors, x_t, time)    -> v_t [B, S, A]
    sample_actions(params, rng, obs, sensors, *, num_steps=10, noise=None) -> actions [B, S, A]

A subclass (a frozen dataclass with `config.pi05`) defines:
  * `init_extra(rng)`: its parameters beside pi0.5's (a dict of new top-level keys, possibly empty);
  * `pi05_hooks(params, sensors, *, rng=None, sink=None)`: the keyword arguments that condition a `Pi05`
    call (`compute_loss`, `velocity`, `sample_actions`). `rng` is the step key when training (None:
    deterministic); `sink`, a dict the hooks fill with diagnostics while the loss is traced;
  * `_validate(obs, sensors)`: its input checks (shapes, dtypes, finite values), run before tracing.

A head with an auxiliary routing loss puts it at `sink["route_loss"]`; the per-(B, S) loss then carries
`route_loss_weight * route_loss` on every element, so its mean is L_flow + lambda L_route.

Shape letters: B batch, S action tokens, A action dims.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from openpi_bridge import batched_random
from openpi_bridge.observation import Observation
from openpi_bridge.pi05 import Pi05
from psr_jax import partition

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class ConditionedPi05:
    """pi0.5 plus what a subclass injects through its hooks (see the module docstring)."""

    config: Any  # a frozen dataclass with `.pi05: Pi05Config`
    remat: bool = True

    route_loss_weight: ClassVar[float] = 0.0

    @functools.cached_property
    def pi05(self) -> Pi05:
        return Pi05(self.config.pi05, remat=self.remat)

    # ---- what a subclass defines ----

    def init_extra(self, rng: jax.Array) -> Params:
        raise NotImplementedError

    def pi05_hooks(self, params: Params, sensors: Any, *, rng: jax.Array | None = None,
                   sink: dict[str, Any] | None = None) -> dict[str, Any]:
        raise NotImplementedError

    def _validate(self, obs: Observation, sensors: Any) -> None:
        raise NotImplementedError

    # ---- parameters ----

    def init(self, rng: jax.Array, pi05_params: Params | None = None) -> Params:
        """The parameters on top of `pi05_params` (a loaded openpi checkpoint) or a fresh pi0.5."""
        k_pi, k_extra = jax.random.split(rng)
        base = self.pi05.init(k_pi) if pi05_params is None else dict(pi05_params)
        unknown = sorted(set(base) - set(partition.PI05_KEYS))
        if unknown:
            raise ValueError(f"pi05_params has keys that are not pi0.5's: {unknown}")
        return {**base, **self.init_extra(k_extra)}

    def abstract_params(self) -> Params:
        return batched_random.eval_shape(self.init, jax.random.key(0))  # traced once (see there)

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
        """pi0.5's flow-matching loss (noise/time drawn from `rng` exactly as openpi does) through the hooks,
        and its diagnostics: `flow_mse` (the flow loss's mean), `route_loss` where the hooks have one, and
        whatever else they put in the sink. `train=True` is openpi's `compute_loss(train=True)` (images
        augmented from its preprocess key), and the hooks get the step key (dropout, where they have it)."""
        self._validate(obs, sensors)
        sink: dict[str, Any] = {}
        hooks = self.pi05_hooks(params, sensors, rng=rng if train else None, sink=sink)
        loss = self.pi05.compute_loss(params, rng, obs, actions, train=train, **hooks)
        metrics = {"flow_mse": jnp.mean(loss)}
        route_loss = sink.pop("route_loss", None)
        if route_loss is not None:
            metrics["route_loss"] = route_loss
            loss = loss + self.route_loss_weight * route_loss
        return loss, {**metrics, **sink}

    def stage2_loss(self, params: Params, rng: jax.Array, obs: Observation, sensors: Any,
                    actions: Float[Array, "B S A"], *, train: bool = False) -> Float[Array, "B S"]:
        return self.stage2_loss_and_metrics(params, rng, obs, sensors, actions, train=train)[0]

    def velocity(
        self, params: Params, obs: Observation, sensors: Any, x_t: Float[Array, "B S A"], time: Float[Array, " B"]
    ) -> Float[Array, "B S A"]:
        self._validate(obs, sensors)
        return self.pi05.velocity(params, obs, x_t, time, **self.pi05_hooks(params, sensors))

    def sample_actions(self, params: Params, rng: jax.Array, obs: Observation, sensors: Any, *, num_steps: int = 10,
                       noise: Float[Array, "B S A"] | None = None) -> Float[Array, "B S A"]:
        """Euler flow with the prefix KV cache; what the hooks derive from the prefix and the sensors is
        computed once per call, before the flow loop."""
        return self._sample(params, rng, obs, sensors, num_steps, noise)

    def _sample(self, params: Params, rng: jax.Array, obs: Observation, sensors: Any, num_steps: int,
                noise: jax.Array | None, **pi05_options: Any) -> Float[Array, "B S A"]:
        self._validate(obs, sensors)
        return self.pi05.sample_actions(params, rng, obs, num_steps=num_steps, noise=noise,
                                        **self.pi05_hooks(params, sensors), **pi05_options)
