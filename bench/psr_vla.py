"""Benchmark PSR-VLA against pi0.5, side by side in one run on one machine (issue 4 item 6).

Per config (`tiny`: the openpi fixture's pi0.5 + the tiny PSR preset; `mid`: pi05_mid + the mid PSR
preset), batch 1, all functions jitted and compiled first, then timed interleaved (one call of each per
round, `--repeats` rounds) so that machine load affects every function alike; medians are reported.

    latency_ratio_<cfg>           PSR-VLA sample_actions (10 steps, Z cached) / pi0.5 sample_actions
    latency_ratio_<cfg>_uncached  the same with Z and the injection K/V recomputed at every flow step
    stage1_step_ratio_<cfg>       value_and_grad of the Stage-1 loss w.r.t. encoder + decoder / pi0.5 step
    stage2_step_ratio_<cfg>       value_and_grad of the Stage-2 loss w.r.t. all but the decoder / pi0.5 step

    python bench/psr_vla.py [--out FILE] [--repeats 10] [--configs tiny,mid]

The paper reports +10 ms per request over pi0.5 on an RTX 5080; our target is latency_ratio_mid <= 1.10.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp

# bench/pi05.py sits beside this script (run as `python bench/psr_vla.py`).
from pi05 import DEFAULT_FIXTURE, random_batch, random_params

from openpi_bridge.config import Pi05Config
from psr_jax import partition
from psr_jax.psr_vla import PSRVLA, tiny_config_for, vla_preset
from psr_jax.vla_parity import perturb_injection, random_sensors


def make_model(name: str, fixture: pathlib.Path) -> PSRVLA:
    if name == "tiny":
        return PSRVLA(tiny_config_for(Pi05Config.from_fixture_meta(json.loads((fixture / "meta.json").read_text()))))
    if name == "mid":
        return PSRVLA(vla_preset("mid"))
    raise ValueError(f"unknown benchmark config {name!r}; expected tiny or mid")


def make_functions(model: PSRVLA, params, seed: int = 0):
    """{name: (jitted callable, args)} for the six timed functions."""
    obs, actions = random_batch(model.config.pi05, seed)
    sensors = jax.device_put(random_sensors(model, 1, seed))
    p = model.config.psr
    ones = jnp.ones((1, p.horizon), bool)
    targets = {
        "future_ft": jnp.zeros((1, p.horizon, p.ft_channels)),
        "future_effort": jnp.zeros((1, p.horizon, p.effort_channels)),
        "future_mask": ones,
        "displacement": jnp.zeros((1, p.action_dim)),
        "displacement_mask": jnp.ones((1, p.action_dim), bool),
    }
    rng = jax.random.key(seed)
    pi05_params = {k: params[k] for k in partition.PI05_KEYS}
    s1_train, s1_frozen = partition.split(params, "stage1")
    s2_train, s2_frozen = partition.split(params, "stage2")

    def pi05_sample(pp):
        return model.pi05.sample_actions(pp, rng, obs, num_steps=10)

    def vla_sample(pp):
        return model.sample_actions(pp, rng, obs, sensors, num_steps=10)

    def vla_sample_uncached(pp):
        return model.sample_actions(pp, rng, obs, sensors, num_steps=10, cache_z=False)

    def pi05_step(pp):
        return jax.value_and_grad(lambda q: jnp.mean(model.pi05.compute_loss(q, rng, obs, actions)))(pp)

    def stage1_step(train, frozen):
        return jax.value_and_grad(lambda t: model.stage1_loss(partition.merge(t, frozen), obs, sensors, targets)[0])(train)

    def stage2_step(train, frozen):
        def loss(t):
            return jnp.mean(model.stage2_loss(partition.merge(t, frozen), rng, obs, sensors, actions))

        return jax.value_and_grad(loss)(train)

    return {
        "pi05_sample_actions": (pi05_sample, (pi05_params,)),
        "psr_vla_sample_actions": (vla_sample, (params,)),
        "psr_vla_sample_actions_uncached": (vla_sample_uncached, (params,)),
        "pi05_train_step": (pi05_step, (pi05_params,)),
        "stage1_train_step": (stage1_step, (s1_train, s1_frozen)),
        "stage2_train_step": (stage2_step, (s2_train, s2_frozen)),
    }


def time_interleaved(functions, repeats: int) -> dict[str, dict[str, float]]:
    compiled, out = {}, {}
    for name, (fn, args) in functions.items():
        t0 = time.perf_counter()
        compiled[name] = (jax.jit(fn).lower(*args).compile(), args)
        out[name] = {"compile_s": time.perf_counter() - t0}
        jax.block_until_ready(compiled[name][0](*args))  # warm-up
    runs = {name: [] for name in compiled}
    for _ in range(repeats):
        for name, (fn, args) in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            runs[name].append(time.perf_counter() - t0)
    for name in compiled:
        out[name]["median_s"] = statistics.median(runs[name])
    return out


def bench_config(name: str, fixture: pathlib.Path, repeats: int) -> tuple[dict[str, float], dict]:
    model = make_model(name, fixture)
    pi05_params = random_params(model.pi05, seed=0)
    # Non-zero injection output projections: timing must not depend on them, but be realistic anyway.
    params = perturb_injection(model.init(jax.random.key(0), pi05_params))
    timings = time_interleaved(make_functions(model, params), repeats)
    t = {k: v["median_s"] for k, v in timings.items()}
    ratios = {
        f"latency_ratio_{name}": t["psr_vla_sample_actions"] / t["pi05_sample_actions"],
        f"latency_ratio_{name}_uncached": t["psr_vla_sample_actions_uncached"] / t["pi05_sample_actions"],
        f"stage1_step_ratio_{name}": t["stage1_train_step"] / t["pi05_train_step"],
        f"stage2_step_ratio_{name}": t["stage2_train_step"] / t["pi05_train_step"],
        f"latency_overhead_ms_{name}": 1e3 * (t["psr_vla_sample_actions"] - t["pi05_sample_actions"]),
    }
    return ratios, timings


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", help="write ratios and timings as JSON")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--configs", default="tiny,mid")
    parser.add_argument("--fixture", default=str(DEFAULT_FIXTURE))
    args = parser.parse_args(argv)

    result: dict = {"timings": {}}
    device = jax.devices()[0]
    for name in args.configs.split(","):
        ratios, timings = bench_config(name, pathlib.Path(args.fixture).resolve(), args.repeats)
        result.update(ratios)
        result["timings"][name] = timings
        print(f"\n[{name}] on {device.platform} ({device.device_kind}), batch 1, interleaved median of {args.repeats}")
        print(f"{'function':<34} {'compile':>9} {'median':>10}")
        for fn_name, tv in timings.items():
            print(f"{fn_name:<34} {tv['compile_s']:>8.1f}s {tv['median_s']:>9.4f}s")
        for key, value in ratios.items():
            print(f"{key:<34} {value:>10.3f}")
    if args.out:
        out = pathlib.Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
