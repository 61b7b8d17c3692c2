"""`psr parity FIXTURE_DIR`: recompute an openpi fixture's pi0.5 outputs and compare them.

A fixture directory (format of `tests/fixtures/openpi_pi05_tiny_a/`) holds `meta.json` (the model's
sizes under `config`), `params/` and `params_bf16/` (openpi checkpoints) and `reference.npz` (inputs
`obs/*`, `x_t`, `time`, `noise`, `actions`, `loss_explicit/noise`, and openpi's outputs). Everything the
model needs is read from there, so any fixture of this format works, whatever its sizes.

Each output present in `reference.npz` is recomputed under `jax.jit` and scored by its max absolute
error and its relative error max|ours - ref| / max|ref|; the run passes when every relative error is
within `TOLERANCE` (gradients: `GRAD_TOLERANCE`). Boolean and integer outputs (masks, positions) must
match exactly (any mismatch gives a relative error >= 1 / max|ref|).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import re
import sys
import zipfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from openpi_bridge.checkpoint import flatten_params, load_params
from openpi_bridge.config import Pi05Config
from openpi_bridge.errors import ExpectedError
from openpi_bridge.observation import Observation, preprocess_observation
from openpi_bridge.pi05 import Pi05

TOLERANCE = 1e-5  # relative, every output but gradients (openpi's own jit vs eager differ by ~1e-6)
GRAD_TOLERANCE = 1e-4  # relative, per parameter gradient
ROUNDOFF = float(np.finfo(np.float32).eps)  # a gradient leaf below this fraction of the gradient is round-off
GRAD_PREFIX = "grads_loss_explicit_mean/"
BF16_PREFIX = "bf16params/"
_DEFAULT_LOSS_KEY = 7
_DEFAULT_NUM_STEPS = 10
PARITY_HELP = "recompute an openpi pi0.5 fixture's outputs and compare (fails above 1e-5 relative, grads 1e-4)"

# Reference outputs of the float32 checkpoint that `_outputs` recomputes (gradients come on top).
OUTPUT_NAMES: tuple[str, ...] = (
    "embed_prefix/tokens",
    "embed_prefix/input_mask",
    "embed_prefix/ar_mask",
    "joint/prefix_tokens",
    "joint/prefix_input_mask",
    "joint/prefix_ar_mask",
    "joint/suffix_tokens",
    "joint/suffix_input_mask",
    "joint/suffix_ar_mask",
    "joint/adarms_cond",
    "joint/attn_mask",
    "joint/positions",
    "joint/prefix_out",
    "joint/suffix_out",
    "v_t",
    "prefix_kv_cache/k",
    "prefix_kv_cache/v",
    "sample_actions",
    "sample_actions_num_steps_1",
    "loss",
    "loss_internal/noise",
    "loss_internal/time",
    "loss_internal/loss_recomputed",
    "loss_explicit/x_t",
    "loss_explicit/u_t",
    "loss_explicit/v_t",
    "loss_explicit/loss",
    "loss_explicit/loss_mean",
)
BF16_NAMES: tuple[str, ...] = ("v_t", "sample_actions")


@dataclasses.dataclass(frozen=True)
class Row:
    name: str
    max_abs: float
    max_rel: float
    tolerance: float
    note: str = ""

    @property
    def passed(self) -> bool:
        return math.isfinite(self.max_rel) and self.max_rel <= self.tolerance


@dataclasses.dataclass(frozen=True)
class ParityReport:
    fixture: str
    rows: tuple[Row, ...]
    skipped: tuple[str, ...]  # outputs this tool knows but the fixture does not hold

    @property
    def worst_rel(self) -> float:
        return max((r.max_rel for r in self.rows), default=math.inf)

    @property
    def passed(self) -> bool:
        return bool(self.rows) and all(r.passed for r in self.rows)

    def to_json(self) -> dict[str, Any]:
        return {
            "fixture": self.fixture,
            "outputs": {r.name: {"max_abs": r.max_abs, "max_rel": r.max_rel} for r in self.rows},
            "worst_rel": self.worst_rel,
            "passed": self.passed,
        }

    def format_table(self) -> str:
        width = max([len(r.name) for r in self.rows] + [6])
        lines = [f"{'output':<{width}}  {'max_abs':>10}  {'max_rel':>10}  {'tol':>7}  ok", "-" * (width + 40)]
        for r in self.rows:
            mark = "ok" if r.passed else "FAIL"
            note = f"  {r.note}" if r.note else ""
            lines.append(f"{r.name:<{width}}  {r.max_abs:10.3e}  {r.max_rel:10.3e}  {r.tolerance:7.0e}  {mark}{note}")
        if self.skipped:
            lines.append(f"not in this fixture (skipped): {', '.join(self.skipped)}")
        verdict = "PASSED" if self.passed else "FAILED"
        lines.append(f"{verdict}: {len(self.rows)} outputs, worst relative error {self.worst_rel:.3e}")
        return "\n".join(lines)


def compare(name: str, ours: Any, ref: np.ndarray, tolerance: float, *, group_scale: float | None = None) -> Row:
    """max|ours - ref| and max|ours - ref| / max|ref| (booleans and ints compared as numbers).

    `group_scale` (gradients): max|ref| over all leaves of the gradient. A leaf whose own max|ref| is at
    float32 round-off of that scale (<= eps_f32 * group_scale) is zero in exact arithmetic, e.g. the
    SigLIP attention key bias, whose gradient vanishes because softmax ignores a shift shared by all
    keys; there both sides are round-off noise and the error is measured against `group_scale`.
    """
    ours = np.asarray(ours)
    if ours.shape != ref.shape:
        return Row(name, math.inf, math.inf, tolerance, note=f"shape {ours.shape} != reference {ref.shape}")
    a, b = ours.astype(np.float64), ref.astype(np.float64)
    if not np.all(np.isfinite(a)):
        return Row(name, math.inf, math.inf, tolerance, note="non-finite values")
    max_abs = float(np.max(np.abs(a - b))) if a.size else 0.0
    scale = float(np.max(np.abs(b))) if b.size else 0.0
    note = ""
    if group_scale is not None and scale <= ROUNDOFF * group_scale and max_abs > 0:
        note = f"round-off-level reference (max|ref| {scale:.1e}); relative to the gradient's max|ref| {group_scale:.2e}"
        scale = group_scale
    if scale > 0:
        max_rel = max_abs / scale
    else:
        max_rel = 0.0 if max_abs == 0 else math.inf
    return Row(name, max_abs, max_rel, tolerance, note=note)


# --------------------------------------------------------------------------------------------------
# Fixture reading


class FixtureError(ExpectedError, ValueError):
    """A directory that is not a readable openpi fixture (unparsable meta.json or reference.npz, missing inputs)."""


@dataclasses.dataclass(frozen=True)
class Fixture:
    root: pathlib.Path
    meta: dict[str, Any]
    config: Pi05Config
    reference: Mapping[str, np.ndarray]

    @property
    def loss_key(self) -> int:
        """The integer seed of compute_loss's key, as `meta.json` documents it (openpi fixtures: 7)."""
        return _meta_int(self.meta, "loss", r"key\((\d+)\)", _DEFAULT_LOSS_KEY)

    @property
    def num_steps(self) -> int:
        return _meta_int(self.meta, "sample_actions", r"num_steps=(\d+)", _DEFAULT_NUM_STEPS)

    def observation(self) -> Observation:
        ref, cfg = self.reference, self.config
        missing = [k for k in (f"obs/images/{c}" for c in cfg.image_keys) if k not in ref]
        if missing:
            raise FixtureError(f"{self.root}/reference.npz lacks inputs {missing}")
        masks = {c: ref[f"obs/image_masks/{c}"] for c in cfg.image_keys if f"obs/image_masks/{c}" in ref}
        prompt = ref["obs/tokenized_prompt"] if "obs/tokenized_prompt" in ref else None
        prompt_mask = ref["obs/tokenized_prompt_mask"] if "obs/tokenized_prompt_mask" in ref else None
        return Observation(
            images={c: ref[f"obs/images/{c}"] for c in cfg.image_keys},
            image_masks=masks,
            state=ref["obs/state"],
            tokenized_prompt=prompt,
            tokenized_prompt_mask=prompt_mask,
        )


def _meta_int(meta: Mapping[str, Any], output: str, pattern: str, default: int) -> int:
    text = str(meta.get("outputs", {}).get(output, ""))
    match = re.search(pattern, text)
    return int(match.group(1)) if match else default


def load_fixture(fixture_dir: str | pathlib.Path) -> Fixture:
    root = pathlib.Path(fixture_dir).resolve()
    for part in ("meta.json", "reference.npz", "params"):
        if not (root / part).exists():
            raise FileNotFoundError(f"{root}: not an openpi fixture directory (no {part})")
    try:
        meta = json.loads((root / "meta.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FixtureError(f"{root / 'meta.json'}: not valid JSON ({e})") from e
    config = Pi05Config.from_fixture_meta(meta)
    try:
        with np.load(root / "reference.npz") as npz:
            reference = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:  # np.load: not a zip / pickled / truncated
        raise FixtureError(f"{root / 'reference.npz'}: not a readable .npz ({e})") from e
    return Fixture(root=root, meta=meta, config=config, reference=reference)


# --------------------------------------------------------------------------------------------------
# Recomputation


def make_output_fn(model: Pi05, *, num_steps: int):
    """One jitted function computing every fixture output (and the explicit-loss gradients) at once."""

    def outputs(params, obs, x_t, time, noise, actions, explicit_noise, loss_key):
        out: dict[str, Any] = {}
        pre_obs = preprocess_observation(obs, model.config)
        prefix = model.embed_prefix(params, pre_obs)
        out["embed_prefix/tokens"] = out["joint/prefix_tokens"] = prefix.tokens
        out["embed_prefix/input_mask"] = out["joint/prefix_input_mask"] = prefix.input_mask
        out["embed_prefix/ar_mask"] = out["joint/prefix_ar_mask"] = prefix.ar_mask

        joint = model.joint_forward(params, prefix, x_t, time)
        out["joint/suffix_tokens"] = joint.suffix.tokens
        out["joint/suffix_input_mask"] = joint.suffix.input_mask
        out["joint/suffix_ar_mask"] = joint.suffix.ar_mask
        out["joint/adarms_cond"] = joint.suffix.adarms_cond
        out["joint/attn_mask"] = joint.attn_mask
        out["joint/positions"] = joint.positions
        out["joint/prefix_out"] = joint.prefix_out
        out["joint/suffix_out"] = joint.suffix_out
        out["v_t"] = joint.v_t

        out["prefix_kv_cache/k"], out["prefix_kv_cache/v"] = model.prefix_kv_cache(params, prefix)
        out["sample_actions"] = model.sample_actions(params, loss_key, obs, num_steps=num_steps, noise=noise)
        out["sample_actions_num_steps_1"] = model.sample_actions(params, loss_key, obs, num_steps=1, noise=noise)

        out["loss"] = model.compute_loss(params, loss_key, obs, actions)
        drawn_noise, drawn_time = model.draw_noise_and_time(loss_key, actions)
        out["loss_internal/noise"], out["loss_internal/time"] = drawn_noise, drawn_time
        out["loss_internal/loss_recomputed"] = model.loss_from_noise(params, obs, actions, drawn_noise, drawn_time)

        t = time[:, None, None]
        out["loss_explicit/x_t"] = t * explicit_noise + (1 - t) * actions
        out["loss_explicit/u_t"] = explicit_noise - actions
        out["loss_explicit/v_t"] = model.velocity(params, obs, out["loss_explicit/x_t"], time)

        def mean_loss(p):
            loss = model.loss_from_noise(p, obs, actions, explicit_noise, time)
            return jnp.mean(loss), loss

        (loss_mean, loss), grads = jax.value_and_grad(mean_loss, has_aux=True)(params)
        out["loss_explicit/loss"], out["loss_explicit/loss_mean"] = loss, loss_mean
        out["grads"] = grads
        return out

    return jax.jit(outputs)


def run_parity(fixture_dir: str | pathlib.Path) -> ParityReport:
    """Recompute every pi0.5 output of the fixture from its f32 and bf16 checkpoints and score it."""
    fx = load_fixture(fixture_dir)
    ref = fx.reference
    model = Pi05(fx.config)
    abstract = model.abstract_params()
    fn = make_output_fn(model, num_steps=fx.num_steps)
    obs = fx.observation()
    for name in ("x_t", "time", "noise", "actions", "loss_explicit/noise"):
        if name not in ref:
            raise FixtureError(f"{fx.root}/reference.npz lacks input {name!r}")
    inputs = (obs, ref["x_t"], ref["time"], ref["noise"], ref["actions"], ref["loss_explicit/noise"])
    key = jax.random.key(fx.loss_key)

    rows, skipped = [], []
    params = load_params(fx.root / "params", abstract, dtype=jnp.float32)
    out = jax.device_get(fn(params, *inputs, key))
    for name in OUTPUT_NAMES:
        if name in ref:
            rows.append(compare(name, out[name], ref[name], TOLERANCE))
        else:
            skipped.append(name)
    grads = flatten_params(out["grads"])
    grad_refs = [ref[GRAD_PREFIX + p] for p in grads if GRAD_PREFIX + p in ref]
    grad_scale = max((float(np.max(np.abs(g))) for g in grad_refs if g.size), default=0.0)
    for path in sorted(grads):
        name = GRAD_PREFIX + path
        if name in ref:
            rows.append(compare(name, grads[path], ref[name], GRAD_TOLERANCE, group_scale=grad_scale))
        else:
            skipped.append(name)

    bf16_names = [BF16_PREFIX + n for n in BF16_NAMES]
    if (fx.root / "params_bf16").exists() and any(n in ref for n in bf16_names):
        # bf16 leaves upcast to float32, exactly as the fixture computed them.
        params_bf16 = load_params(fx.root / "params_bf16", abstract, dtype=jnp.float32)
        out = jax.device_get(fn(params_bf16, *inputs, key))
        for n in BF16_NAMES:
            name = BF16_PREFIX + n
            if name in ref:
                rows.append(compare(name, out[n], ref[name], TOLERANCE))
            else:
                skipped.append(name)
    else:
        skipped.extend(bf16_names)
    return ParityReport(fixture=str(fx.root), rows=tuple(rows), skipped=tuple(skipped))


# --------------------------------------------------------------------------------------------------
# CLI


def write_report(report: Any, json_path: str | None) -> int:
    """Print a report's table, write its JSON to `json_path` (if given); 0 if it passed, else 1.

    Any report with `format_table()`, `to_json()` and `passed` (this module's `ParityReport`, or a model
    built on pi0.5 that checks itself against the same fixture)."""
    print(report.format_table())
    if json_path:
        path = pathlib.Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report.to_json(), indent=1) + "\n")
    return 0 if report.passed else 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The fixture directory and `--json FILE`, shared with commands that check other models on a fixture."""
    parser.add_argument("fixture_dir", help="fixture directory with meta.json, params/, params_bf16/, reference.npz")
    parser.add_argument("--json", metavar="FILE", help="also write {outputs: {name: {max_abs, max_rel}}, worst_rel, passed}")


def _main(args: argparse.Namespace) -> int:
    return write_report(run_parity(args.fixture_dir), args.json)


def register(subparsers: argparse._SubParsersAction) -> None:
    """pi0.5 only. `psr parity` itself (which adds `--model psr_vla`) is registered by `psr_jax.parity_cli`:
    this package sits below psr_jax and knows nothing of it."""
    parser = subparsers.add_parser("parity", help=PARITY_HELP, description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    parser.set_defaults(func=_main)


if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="python -m openpi_bridge.parity")
    register(_p.add_subparsers(dest="command", required=True))
    _a = _p.parse_args(["parity", *sys.argv[1:]])
    sys.exit(_a.func(_a))
