"""The Stage-2 methods the paper compares, each a small module with one interface (`methods.base`).

    name        module         what conditions pi0.5                                  new top-level key
    pi05        pi05_method    nothing (no F/T input)                                  -
    forcevla    forcevla       ForceVLA's FVLMoE on the prefix output + a force token  forcevla
    forcevla2   forcevla2      adapted ForceVLA2 short-horizon pathway                 forcevla2
    psr_vla     psr_jax.psr_vla  PSR hierarchy Z by gated cross-attention (the paper)  psr_encoder, ...

`get_method(name, vla_config)` builds any of them from the PSR-VLA config a training preset holds: the
baselines take its pi0.5 config and read the same sensor batches (`SensorSpec.of(vla_config.psr)`), so
every method trains on exactly the data PSR-VLA trains on. Ablations of PSR-VLA are config
(`injection.alignment`, Stage-2 `--init none`), not methods.
"""

from __future__ import annotations

import difflib
from typing import Any

from psr_jax.methods.base import OutputHeadMethod, SensorSpec, count_params, stage2_loss_and_metrics

METHODS: tuple[str, ...] = ("pi05", "forcevla", "forcevla2", "psr_vla")
DEFAULT_METHOD = "psr_vla"

__all__ = ["DEFAULT_METHOD", "METHODS", "OutputHeadMethod", "SensorSpec", "count_params", "get_method",
           "method_config", "method_from_dict", "method_to_dict", "stage2_loss_and_metrics"]


def check_method(name: str) -> str:
    if name not in METHODS:
        close = difflib.get_close_matches(name, METHODS, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown method {name!r}; available: {list(METHODS)}.{hint}")
    return name


def method_config(name: str, vla_config: Any, **head: Any) -> Any:
    """The config of method `name` derived from a `PSRVLAConfig` (`head` overrides the method's head fields)."""
    check_method(name)
    pi05, spec = vla_config.pi05, SensorSpec.of(vla_config.psr)
    if name == "pi05":
        from psr_jax.methods.pi05_method import Pi05MethodConfig

        if head:
            raise ValueError(f"pi05 has no head to configure; got {sorted(head)}")
        return Pi05MethodConfig(pi05=pi05)
    if name == "forcevla":
        from psr_jax.methods.forcevla import forcevla_config

        return forcevla_config(pi05, spec, **head)
    if name == "forcevla2":
        from psr_jax.methods.forcevla2 import forcevla2_config

        return forcevla2_config(pi05, spec, **head)
    if head:
        raise ValueError("psr_vla is configured through its PSRVLAConfig (injection.*, psr.*), not head fields")
    return vla_config


def get_method(name: str, vla_config: Any, *, remat: bool = True, **head: Any) -> Any:
    """The model of method `name`: `PSRVLA` for psr_vla, else the baseline built on the same pi0.5."""
    cfg = method_config(name, vla_config, **head)
    if name == "psr_vla":
        from psr_jax.psr_vla import PSRVLA

        return PSRVLA(cfg, remat=remat)
    if name == "pi05":
        from psr_jax.methods.pi05_method import Pi05Method

        return Pi05Method(cfg, remat=remat)
    if name == "forcevla":
        from psr_jax.methods.forcevla import ForceVLA

        return ForceVLA(cfg, remat=remat)
    from psr_jax.methods.forcevla2 import ForceVLA2

    return ForceVLA2(cfg, remat=remat)


def _config_class(name: str) -> type:
    if name == "pi05":
        from psr_jax.methods.pi05_method import Pi05MethodConfig as cls
    elif name == "forcevla":
        from psr_jax.methods.forcevla import ForceVLAConfig as cls
    else:
        from psr_jax.methods.forcevla2 import ForceVLA2Config as cls
    return cls


def method_to_dict(model: Any) -> dict[str, Any]:
    """{"method": name, "config": plain JSON values} of any method (a saved policy's manifest holds it)."""
    import dataclasses

    from psr_jax.psr_vla import PSRVLA, _jsonable, config_to_dict

    if isinstance(model, PSRVLA):
        return {"method": "psr_vla", "config": config_to_dict(model.config)}
    name = check_method(getattr(model, "name", ""))
    return {"method": name, "config": _jsonable(dataclasses.asdict(model.config), "config")}


def method_from_dict(d: Any, *, remat: bool = True) -> Any:
    """Inverse of `method_to_dict`; unknown methods and unknown config keys (at any depth) are errors."""
    from psr_jax.psr_vla import PSRVLA, _build, _check_keys, config_from_dict

    if not isinstance(d, dict) or set(d) != {"method", "config"}:
        raise ValueError(f"method_from_dict: expected {{'method', 'config'}}, got {sorted(d) if isinstance(d, dict) else d!r}")
    name = check_method(d["method"])
    if name == "psr_vla":
        return PSRVLA(config_from_dict(d["config"]), remat=remat)
    cls = _config_class(name)
    _check_keys(cls, d["config"], "config")
    config = _build(cls, d["config"])
    if name == "pi05":
        from psr_jax.methods.pi05_method import Pi05Method as model_cls
    elif name == "forcevla":
        from psr_jax.methods.forcevla import ForceVLA as model_cls
    else:
        from psr_jax.methods.forcevla2 import ForceVLA2 as model_cls
    return model_cls(config, remat=remat)
