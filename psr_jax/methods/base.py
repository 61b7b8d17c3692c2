"""What every Stage-2 method shares: pi0.5 plus (optionally) a head on the action expert's output.

A method is a frozen dataclass with the interface `PSRVLA` has for Stage 2 and serving, so training,
serving, evaluation and rollout run one code path whatever the method. That interface (init, Stage-2
loss, velocity, sampling) is implemented once, in `psr_jax.conditioned_pi05.ConditionedPi05`, for
PSR-VLA and the baselines alike; a method adds `config`, `name` and `num_params()`.

`OutputHeadMethod` is the common body of the baselines that condition pi0.5 through
`openpi_bridge.pi05`'s generic action-expert output hook: a subclass defines its parameter key, how to
initialise its head, and `output_hook_factory(params, sensors, sink)`. The factory runs once per pi0.5
call (in sampling on the prefix pass, before the flow loop), so whatever the head derives from the
prefix and the sensors is computed once per request; the hook it returns runs at every flow step.

Router diagnostics reach the caller through `sink`, a dict the factory fills while the loss is traced
(the hook runs outside any inner transformation of pi0.5, in the caller's trace). A head that has an
auxiliary routing loss puts it at `sink["route_loss"]` (`ConditionedPi05` adds `route_loss_weight` times
it to the loss).

No einsums here; shape letters: B batch, S action tokens, A action dims, h history frames.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from openpi_bridge.observation import Observation
from openpi_bridge.pi05 import OutputHookFactory
from psr_jax import partition
from psr_jax.conditioned_pi05 import ConditionedPi05
from psr_jax.psr_vla import validate_method_inputs  # the one input check, shared with PSR-VLA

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
class OutputHeadMethod(ConditionedPi05):
    """pi0.5 whose action-expert output passes through a method-specific head (see module docstring)."""

    config: Any  # a frozen dataclass with `.pi05: Pi05Config` and `.sensors: SensorSpec | None`
    remat: bool = True

    name: ClassVar[str] = ""
    key: ClassVar[str | None] = None  # the method's top-level parameter key (None: pi0.5 only)

    # ---- parameters ----

    def init_head(self, rng: jax.Array) -> Params:
        raise NotImplementedError

    def init_extra(self, rng: jax.Array) -> Params:
        return {} if self.key is None else {self.key: self.init_head(rng)}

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

    def pi05_hooks(self, params: Params, sensors: Any, *, rng: jax.Array | None = None,
                   sink: dict[str, Any] | None = None) -> dict[str, Any]:
        del rng  # the heads here have no dropout
        return {"output_hook_factory": self.output_hook_factory(params, sensors, sink)}

    def _validate(self, obs: Observation, sensors: Any) -> None:
        validate_method_inputs(self.config.pi05, self.config.sensors, obs, sensors)


def record(sink: dict[str, Any] | None, prefix: str, values: Mapping[str, jax.Array]) -> None:
    """Put `values` into `sink` under `prefix/` (no-op without a sink: serving keeps no diagnostics)."""
    if sink is not None:
        sink.update({f"{prefix}/{k}": v for k, v in values.items()})
