"""`psr parity` on the public openpi fixture: every pi0.5 output, float32 and bf16 checkpoints."""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np
import pytest
from psr_eval.programs import cli

from openpi_bridge import parity

FIXTURE = pathlib.Path(__file__).resolve().parent / "fixtures" / "openpi_pi05_tiny_a"


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """One `psr parity FIXTURE --json FILE` run (one compile) shared by the tests below."""
    out = tmp_path_factory.mktemp("parity") / "parity.json"
    code = cli.main(["parity", str(FIXTURE), "--json", str(out)])
    return code, json.loads(out.read_text())


def test_exit_code_and_json_layout(cli_run):
    code, report = cli_run
    assert code == 0
    assert report["passed"] is True
    assert set(report) >= {"outputs", "worst_rel", "passed"}
    for row in report["outputs"].values():
        assert set(row) == {"max_abs", "max_rel"}
    assert report["worst_rel"] == max(r["max_rel"] for r in report["outputs"].values())


def test_every_reference_output_is_checked(cli_run):
    _, report = cli_run
    with np.load(FIXTURE / "reference.npz") as npz:
        names = set(npz.files)
    inputs = {"x_t", "time", "noise", "actions", "loss_explicit/noise"}
    expected = {n for n in names if not n.startswith(("obs/", "init_params/")) and n not in inputs}
    assert expected == set(report["outputs"])
    assert len([n for n in expected if n.startswith(parity.GRAD_PREFIX)]) == 51


def test_float32_outputs_within_1e5(cli_run):
    _, report = cli_run
    rows = report["outputs"]
    for name in ("embed_prefix/tokens", "prefix_kv_cache/k", "prefix_kv_cache/v", "v_t", "sample_actions",
                 "sample_actions_num_steps_1", "loss", "loss_explicit/loss", "loss_explicit/loss_mean"):
        assert rows[name]["max_rel"] <= 1e-5, (name, rows[name])
    # Masks, positions and the PRNG draws of compute_loss(key(7)) are exact.
    for name in ("embed_prefix/input_mask", "embed_prefix/ar_mask", "joint/attn_mask", "joint/positions",
                 "loss_internal/noise", "loss_internal/time"):
        assert rows[name]["max_abs"] == 0.0, (name, rows[name])
    worst_non_grad = max(r["max_rel"] for n, r in rows.items() if not n.startswith(parity.GRAD_PREFIX))
    assert worst_non_grad <= 1e-5


def test_gradients_within_1e4(cli_run):
    _, report = cli_run
    grads = {n: r for n, r in report["outputs"].items() if n.startswith(parity.GRAD_PREFIX)}
    assert grads and max(r["max_rel"] for r in grads.values()) <= 1e-4


def test_bf16_checkpoint_outputs_within_1e5(cli_run):
    _, report = cli_run
    for name in ("bf16params/v_t", "bf16params/sample_actions"):
        assert report["outputs"][name]["max_rel"] <= 1e-5


def test_compare_scores_mismatches():
    ref = np.array([[1.0, -2.0], [0.5, 4.0]], np.float32)
    row = parity.compare("x", ref + np.array([[0, 0], [0, 0.004]], np.float32), ref, 1e-5)
    assert math.isclose(row.max_abs, 0.004, rel_tol=1e-4) and math.isclose(row.max_rel, 0.001, rel_tol=1e-4)
    assert not row.passed
    assert not parity.compare("m", np.array([True, False]), np.array([True, True]), 1e-5).passed
    assert parity.compare("s", np.zeros(3), np.zeros(4), 1e-5).max_rel == math.inf
    # A round-off-level gradient leaf is judged against the whole gradient's scale.
    tiny = np.array([4e-10, -1e-10], np.float32)
    assert parity.compare("g", tiny * 2, tiny, 1e-4, group_scale=0.2).passed
    assert not parity.compare("g", tiny * 2, tiny, 1e-4).passed


def test_not_a_fixture_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json"):
        parity.run_parity(tmp_path)


# --------------------------------------------------------------------------------------------------
# The tool reads everything from the fixture: a fixture of another size (full multi-head attention,
# other widths, depths, horizon, prompt length, vocabulary, image size and batch) goes through it too.
# Its reference values are this model's own outputs, so this checks the plumbing, not openpi parity.


def _write_fixture(root: pathlib.Path, depth: int = 2) -> None:
    import jax
    import jax.numpy as jnp

    from openpi_bridge.checkpoint import flatten_params, save_params
    from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig
    from openpi_bridge.observation import Observation
    from openpi_bridge.pi05 import Pi05

    pg = {"width": 32, "depth": depth, "mlp_dim": 40, "num_heads": 2, "num_kv_heads": 2, "head_dim": 8}
    ae = {"width": 16, "depth": depth, "mlp_dim": 24, "num_heads": 2, "num_kv_heads": 2, "head_dim": 8}
    sig = {"width": 16, "depth": 1, "mlp_dim": 32, "num_heads": 2, "patch_size": [14, 14]}
    cfg = Pi05Config(paligemma=GemmaConfig(**pg), action_expert=GemmaConfig(**ae), siglip=SiglipConfig(**sig),
                     action_dim=8, action_horizon=4, max_token_len=6, vocab_size=50, dtype="float32",
                     image_resolution=(28, 28))
    model = Pi05(cfg)
    rng = np.random.RandomState(0)
    params = jax.tree.map(lambda a: (0.2 * rng.standard_normal(a.shape)).astype(np.float32), model.abstract_params())
    save_params(root / "params", params)
    params_bf16 = jax.tree.map(lambda a: jnp.asarray(a, jnp.bfloat16), params)
    save_params(root / "params_bf16", params_bf16)

    b = 3
    inputs = {f"obs/images/{c}": rng.uniform(-1, 1, (b, 28, 28, 3)).astype(np.float32) for c in cfg.image_keys}
    inputs.update({f"obs/image_masks/{c}": np.array([True, c != "base_0_rgb", True]) for c in cfg.image_keys})
    inputs["obs/state"] = rng.standard_normal((b, 8)).astype(np.float32)
    inputs["obs/tokenized_prompt"] = rng.randint(0, 50, (b, 6)).astype(np.int32)
    inputs["obs/tokenized_prompt_mask"] = np.arange(6)[None] < np.array([[6], [2], [4]])
    for name in ("x_t", "noise", "actions", "loss_explicit/noise"):
        inputs[name] = rng.standard_normal((b, 4, 8)).astype(np.float32)
    inputs["time"] = np.array([0.2, 0.5, 0.9], np.float32)
    obs = Observation(
        images={c: inputs[f"obs/images/{c}"] for c in cfg.image_keys},
        image_masks={c: inputs[f"obs/image_masks/{c}"] for c in cfg.image_keys},
        state=inputs["obs/state"], tokenized_prompt=inputs["obs/tokenized_prompt"],
        tokenized_prompt_mask=inputs["obs/tokenized_prompt_mask"],
    )
    fn = parity.make_output_fn(model, num_steps=10)
    args = (obs, inputs["x_t"], inputs["time"], inputs["noise"], inputs["actions"], inputs["loss_explicit/noise"],
            jax.random.key(7))
    out = jax.device_get(fn(params, *args))
    out_bf16 = jax.device_get(fn(jax.tree.map(lambda a: a.astype(jnp.float32), params_bf16), *args))
    reference = dict(inputs)
    reference.update({n: np.asarray(out[n]) for n in parity.OUTPUT_NAMES if n != "joint/positions"})
    reference.update({parity.GRAD_PREFIX + p: np.asarray(g) for p, g in flatten_params(out["grads"]).items()})
    reference.update({parity.BF16_PREFIX + n: np.asarray(out_bf16[n]) for n in parity.BF16_NAMES})
    np.savez(root / "reference.npz", **reference)
    meta = {
        "config": {"pi0_config": {"pi05": True, "action_dim": 8, "action_horizon": 4, "max_token_len": 6, "dtype": "float32"},
                   "paligemma": pg, "action_expert": ae, "siglip_decode_variant_override": sig, "vocab_size": 50,
                   "num_image_tokens_per_camera": 4},
        "image_key_order": list(cfg.image_keys),
        "npz_keys": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in reference.items()},
        "outputs": {"loss": "model.compute_loss(jax.random.key(7), obs, actions)", "sample_actions": "num_steps=10"},
    }
    (root / "meta.json").write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def other_fixture(tmp_path_factory):
    """The fixture of another shape, written once (its outputs compile once) for the two tests below."""
    root = tmp_path_factory.mktemp("other_fixture")
    _write_fixture(root)
    return root


def test_another_fixture_shape(other_fixture):
    report = parity.run_parity(other_fixture)
    assert report.passed, report.format_table()
    assert report.skipped == ("joint/positions",)
    assert report.worst_rel < 1e-6
    names = {r.name for r in report.rows}
    assert "grads_loss_explicit_mean/PaliGemma/llm/layers/attn/qkv_einsum_1/w" in names
    assert {"bf16params/v_t", "bf16params/sample_actions"} <= names


def test_off_output_fails_the_run(other_fixture, tmp_path, capsys):
    import shutil

    off = tmp_path / "off"
    shutil.copytree(other_fixture, off)
    with np.load(off / "reference.npz") as npz:
        reference = dict(npz)
    reference["sample_actions"] = reference["sample_actions"] * 1.001  # one output 0.1 % off
    np.savez(off / "reference.npz", **reference)
    assert cli.main(["parity", str(off)]) == 1
    table = capsys.readouterr().out
    assert "sample_actions " in table and "FAIL" in table and "FAILED" in table


# --------------------------------------------------------------------------------------------------
# Shallow action experts (openpi's `dummy` Gemma has 4 layers): PSR-VLA gets min(6, depth) PSR levels.


def _pi05_of_depth(depth: int):
    from openpi_bridge.config import GemmaConfig, Pi05Config, SiglipConfig

    pg = GemmaConfig(width=32, depth=depth, mlp_dim=40, num_heads=2, num_kv_heads=2, head_dim=8)
    ae = GemmaConfig(width=16, depth=depth, mlp_dim=24, num_heads=2, num_kv_heads=2, head_dim=8)
    return Pi05Config(paligemma=pg, action_expert=ae, siglip=SiglipConfig(width=16, depth=1, mlp_dim=32, num_heads=2,
                      patch_size=(14, 14)), action_dim=8, action_horizon=4, max_token_len=6, vocab_size=50,
                      dtype="float32", image_resolution=(28, 28))


# Each depth traces one full PSR-VLA forward with one alignment (all four alignments covered).
_TRACED = {1: "default", 2: "reversed", 4: "shared_z6", 18: "output_level"}


@pytest.mark.parametrize("depth", [1, 2, 4, 18])
def test_tiny_config_for_every_expert_depth_and_alignment(depth):
    import jax
    import jax.numpy as jnp

    from openpi_bridge.observation import Observation
    from psr_jax.injection import ALIGNMENTS
    from psr_jax.psr_vla import PSRVLA, levels_for_expert_depth, tiny_config_for
    from psr_jax.vla_parity import random_sensors

    levels = {1: (0, 1, 0), 2: (1, 1, 0), 4: (1, 2, 1), 18: (2, 3, 1)}[depth]
    assert tuple(levels_for_expert_depth(depth).values()) == levels
    for alignment in ALIGNMENTS:
        model = PSRVLA(tiny_config_for(_pi05_of_depth(depth), alignment=alignment))
        psr = model.config.psr
        assert (psr.num_modality_layers, psr.num_fusion_layers, psr.num_refinement_layers) == levels
        assert psr.num_layers == min(6, depth)
        sites = model.sites
        assert all(0 <= layer < depth for layer in sites.layers), sites
        if alignment != "output_level":
            assert len(sites.layers) == len(set(sites.layers)) == psr.num_layers
        psr_params = jax.eval_shape(model.init_psr, jax.random.key(0))
        assert psr_params["psr_injection"]["eta"].shape == (len(sites.layers),)
        if alignment == _TRACED[depth]:
            b, keys = 2, model.config.pi05.image_keys
            obs = Observation(images={c: jnp.zeros((b, 28, 28, 3)) for c in keys},
                              image_masks={c: jnp.ones((b,), bool) for c in keys}, state=jnp.zeros((b, 8)),
                              tokenized_prompt=jnp.zeros((b, 6), jnp.int32), tokenized_prompt_mask=jnp.ones((b, 6), bool))
            v = jax.eval_shape(lambda p, obs=obs, model=model, b=b: model.velocity(
                p, obs, random_sensors(model, b), jnp.zeros((b, 4, 8)), jnp.full((b,), 0.5)),
                {**model.pi05.abstract_params(), **psr_params})  # = model.abstract_params(), init_psr traced once
            assert v.shape == (b, 4, 8)


@pytest.mark.slow
@pytest.mark.parametrize("depth", [1, 2, 4])
def test_psr_vla_parity_on_shallow_expert_fixtures(tmp_path, depth):
    """`psr parity FIXTURE --model psr_vla` on a pi0.5 whose action expert has `depth` layers (slow: writing
    a fixture compiles every pi0.5 output and its gradients; 110-190 s each on 2 loaded cores)."""
    _write_fixture(tmp_path, depth=depth)
    assert cli.main(["parity", str(tmp_path), "--model", "psr_vla"]) == 0
