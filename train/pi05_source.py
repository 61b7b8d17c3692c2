"""Where a training run's pi0.5 parameters come from: an openpi checkpoint, a Stage-1 run, or a seed.

A preset without a released checkpoint (`sim`: a pi0.5 sized for a CPU) sets `TrainConfig.pi05_seed`; its
pi0.5 is then `Pi05(config.pi05).init(key(pi05_seed))`, drawn once by the run that needs it first and
written into that run directory as `pi05_params/` (openpi's `params/` layout, float32). Stage 2 must
fine-tune exactly the pi0.5 whose image tokens Stage 1's encoder was trained on, so rather than trusting a
seed to regenerate the same bits on another machine or JAX version, later runs read that file:

    1. --pi05 DIR                         that openpi checkpoint (an --init run holding pi05_params/ is an error)
    2. Stage 2 --init S1_RUN              S1_RUN/pi05_params/ when Stage 1 drew its pi0.5 from a seed
    3. a resumed run (RUN_DIR)            RUN_DIR/pi05_params/ when it has one
    4. TrainConfig.pi05_seed is set        a fresh draw, written to RUN_DIR/pi05_params/
    5. none of these                       an error naming --pi05

(`sim_tiny` resolves a missing --pi05 to the embedded fixture before this, in `run._resolve_pi05`.)
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Literal

from psr_train.run_files import PI05_PARAMS

from openpi_bridge.errors import ExpectedError

# The key of the draw: threefry whatever the run's rng_impl, so that a seed means one pi0.5.
PI05_KEY_IMPL = "threefry2x32"


class Pi05SourceError(ExpectedError, ValueError):
    """No pi0.5 to train, or two that disagree: one line, exit 2."""


@dataclasses.dataclass(frozen=True)
class Pi05Source:
    kind: Literal["checkpoint", "stage1_run", "run", "seed"]
    path: pathlib.Path | None = None  # the params directory read (checkpoint, stage1_run, run)
    seed: int | None = None  # kind "seed"

    def describe(self) -> str:
        return f"seed {self.seed}" if self.kind == "seed" else str(self.path)


def choose(pi05: pathlib.Path | None, *, init: pathlib.Path | None, out: pathlib.Path, resuming: bool,
           seed: int | None) -> Pi05Source:
    """The rule of the module docstring; reads nothing but directory listings, writes nothing."""
    from_init = None if init is None else init / PI05_PARAMS
    if pi05 is not None:
        if from_init is not None and from_init.is_dir():
            raise Pi05SourceError(f"--pi05 {pi05}: the --init run {init} was trained on its own pi0.5 ({from_init}), "
                                  f"which Stage 2 must fine-tune; omit --pi05")
        return Pi05Source("checkpoint", path=pi05)
    if from_init is not None:
        if from_init.is_dir():
            return Pi05Source("stage1_run", path=from_init)
        raise Pi05SourceError(f"--init {init}: has no {PI05_PARAMS}/ (Stage 1 ran on a pi0.5 checkpoint); pass that "
                              f"checkpoint with --pi05")
    if resuming and (out / PI05_PARAMS).is_dir():
        return Pi05Source("run", path=out / PI05_PARAMS)
    if seed is not None:
        return Pi05Source("seed", seed=int(seed))
    raise Pi05SourceError("no pi0.5 to train: pass --pi05 OPENPI_PARAMS_DIR (or --set pi05_seed=N for a randomly "
                          "initialized one)")


def draw(pi05_config: Any, seed: int, shardings: Any) -> Any:
    """The seed's pi0.5 in `param_dtype`, on `shardings` (a pure function of config and seed)."""
    import jax

    from openpi_bridge.pi05 import Pi05

    key = jax.random.key(seed, impl=PI05_KEY_IMPL)
    return jax.jit(Pi05(pi05_config, remat=False).init, out_shardings=shardings)(key)


def load(source: Pi05Source, pi05_config: Any, abstract: Any, *, dtype: Any, shardings: Any,
         out: pathlib.Path) -> Any:
    """pi0.5's parameters from `source`, cast to `dtype` on `shardings`; a seed's draw is first written
    (float32) to `out/pi05_params/`, where Stage 2 (`--init out`) and a resumed run read it back."""
    import jax

    from openpi_bridge.checkpoint import load_params, save_params

    if source.kind != "seed":
        return load_params(source.path, abstract, dtype=dtype, shardings=shardings)
    params = draw(pi05_config, source.seed, shardings)
    save_params(out / PI05_PARAMS, params, overwrite=True)
    return jax.tree.map(lambda x: x.astype(dtype) if jax.numpy.issubdtype(x.dtype, jax.numpy.floating) else x, params)
