"""Benchmark pi0.5: jitted `sample_actions` (10 Euler steps, batch 1) and one training step
(`value_and_grad` of the flow-matching loss, batch 1), at the openpi fixture's tiny size and a mid size.

Reports the compile time and the median of 10 timed runs (after one warm-up call) of each function.

    python bench/pi05.py [--out FILE] [--fixture DIR] [--repeats 10]

`--out` writes {"tiny": {"sample_actions_s", "train_step_s", "compile_s", ...}, "mid": {...}}.
The "openpi*" columns are figures from elsewhere, quoted, not measured by this script: openpi's own code
(jax 0.5.3, median of 10) on a quiet machine of the same kind (2 CPU cores, load < 2), run alternating
with this benchmark in separate processes, took 0.119 s / 0.382 s (tiny: sample_actions / train step) and
0.586 s / 1.997 s (mid) (the project's design notes, STACK.md). Absolute times on shared machines move
2-3x with load; compare them only with this script's numbers from a quiet run.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from openpi_bridge.checkpoint import load_params
from openpi_bridge.config import Pi05Config, pi05_preset
from openpi_bridge.observation import Observation
from openpi_bridge.pi05 import Pi05

ROOT = pathlib.Path(__file__).resolve().parents[1]
DEFAULT_FIXTURE = ROOT / "tests" / "fixtures" / "openpi_pi05_tiny_a"
# Quoted from elsewhere (STACK.md; see the docstring): openpi's own code on a quiet 2-core CPU, seconds
# (sample_actions, train step). Not measured here.
OPENPI_CPU = {"tiny": (0.119, 0.382), "mid": (0.586, 1.997)}


def random_params(model: Pi05, seed: int) -> dict:
    """Parameters of the right shapes, N(0, 0.02²) (values do not affect timing; no init to compile)."""
    rng = np.random.RandomState(seed)
    return jax.tree.map(lambda a: jnp.asarray(0.02 * rng.standard_normal(a.shape), a.dtype), model.abstract_params())


def random_batch(config: Pi05Config, seed: int, batch: int = 1) -> tuple[Observation, jax.Array]:
    rng = np.random.RandomState(seed)
    images = {k: rng.uniform(-1, 1, (batch, *config.image_resolution, 3)).astype(np.float32) for k in config.image_keys}
    prompt = rng.randint(0, config.vocab_size, (batch, config.max_token_len)).astype(np.int32)
    prompt_mask = np.arange(config.max_token_len)[None].repeat(batch, 0) < config.max_token_len // 2
    obs = Observation(
        images=images,
        image_masks={k: np.ones((batch,), bool) for k in config.image_keys},
        state=rng.standard_normal((batch, config.action_dim)).astype(np.float32),
        tokenized_prompt=prompt,
        tokenized_prompt_mask=prompt_mask,
    )
    actions = rng.standard_normal((batch, config.action_horizon, config.action_dim)).astype(np.float32)
    return jax.device_put(obs), jnp.asarray(actions)


def _timed(fn, args, repeats: int) -> tuple[float, float]:
    """(compile seconds, median seconds of `repeats` runs after one warm-up)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, statistics.median(runs)


def bench(model: Pi05, params: dict, repeats: int, seed: int = 0) -> dict[str, float]:
    obs, actions = random_batch(model.config, seed)
    rng = jax.random.key(seed)

    def sample(params, rng, obs):
        return model.sample_actions(params, rng, obs, num_steps=10)

    def train_step(params, rng, obs, actions):
        return jax.value_and_grad(lambda p: jnp.mean(model.compute_loss(p, rng, obs, actions)))(params)

    sample_compile, sample_s = _timed(sample, (params, rng, obs), repeats)
    train_compile, train_s = _timed(train_step, (params, rng, obs, actions), repeats)
    n_params = sum(math.prod(x.shape) for x in jax.tree.leaves(params))
    return {
        "sample_actions_s": sample_s,
        "train_step_s": train_s,
        "compile_s": sample_compile + train_compile,
        "sample_actions_compile_s": sample_compile,
        "train_step_compile_s": train_compile,
        "num_params": n_params,
    }


def main(argv: list[str] | None = None) -> dict[str, dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", help="write the results as JSON to this file")
    parser.add_argument("--fixture", default=str(DEFAULT_FIXTURE), help="openpi fixture giving the tiny config and weights")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args(argv)

    fixture = pathlib.Path(args.fixture).resolve()
    tiny = Pi05(Pi05Config.from_fixture_meta(json.loads((fixture / "meta.json").read_text())))
    mid = Pi05(pi05_preset("pi05_mid"))
    cases = {
        "tiny": (tiny, load_params(fixture / "params", tiny.abstract_params(), dtype=jnp.float32)),
        "mid": (mid, random_params(mid, seed=0)),
    }
    results = {name: bench(model, params, args.repeats) for name, (model, params) in cases.items()}

    device = jax.devices()[0]
    print(f"pi0.5 benchmark on {device.platform} ({device.device_kind}), batch 1, median of {args.repeats}")
    header = f"{'config':<6} {'params':>11} {'sample_actions':>15} {'openpi*':>7} {'train_step':>11} {'openpi*':>7} {'compile':>8}"
    print(header)
    print("-" * len(header))
    for name, r in results.items():
        ref_sample, ref_train = OPENPI_CPU[name]
        print(
            f"{name:<6} {r['num_params']:>11,} {r['sample_actions_s']:>14.3f}s {ref_sample:>6.3f}s "
            f"{r['train_step_s']:>10.3f}s {ref_train:>6.3f}s {r['compile_s']:>7.1f}s"
        )
    print("(* quoted, not measured by this run: openpi's own code, jax 0.5.3, on a quiet machine of this kind, "
          "alternating with this benchmark in separate processes; STACK.md)")
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=1) + "\n")
    return results


if __name__ == "__main__":
    main()
