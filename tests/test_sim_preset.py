"""The `sim` policy preset (issue 17 item 3): native 64 px SigLIP, a seed-drawn pi0.5 that Stage 2 takes
from Stage 1's run (end to end on test_train.py's small setup; in the preset itself, slow), the head camera's
geometric augmentation measured and off."""

from __future__ import annotations

import functools
import json

import augmax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from psr_eval.programs import cli
from psr_train import config as cfg_lib
from psr_train import pi05_source
from psr_train.policy import load_policy

from openpi_bridge.checkpoint import flatten_params, load_params
from openpi_bridge.config import pi05_preset
from openpi_bridge.observation import Observation, augment_image, geometric_transforms, preprocess_observation
from openpi_bridge.pi05 import Pi05
from psr_jax.methods import count_params
from psr_jax.psr_vla import PSRVLA, vla_preset


def test_sim_preset_sizes():
    for stage in ("stage1", "stage2"):
        c = cfg_lib.preset("sim", stage)
        assert c.pi05 == pi05_preset("pi05_sim").replace(action_horizon=30) and c.pi05_seed == 0
        assert c.data.batch_size == 32
        assert (c.psr.ft_channels, c.psr.effort_channels) == (12, 14)  # the simulator's channels
        assert c.psr.horizon == c.pi05.action_horizon == 30  # the paper's p = k = 30 (1.0 s at 30 Hz)
    p = pi05_preset("pi05_sim")
    assert p.image_resolution == (64, 64) and p.siglip.patch_size == (16, 16)
    assert p.num_image_tokens == 16 and p.prefix_len == 3 * 16 + 40
    assert p.augment_geometry == 0.0
    model = PSRVLA(vla_preset("sim"))
    # One injection after every action-expert layer, one PSR level each (levels_for_expert_depth(4)).
    assert model.sites.layers == (0, 1, 2, 3) and model.config.psr.num_layers == 4
    a = model.abstract_params()
    n_pi05 = count_params({k: a[k] for k in ("PaliGemma", "action_in_proj", "time_mlp_in", "time_mlp_out",
                                             "action_out_proj")})
    # The encoder in the paper's proportion to its pi0.5 (1.17 B / 3.35 B = 0.35).
    assert 0.25 < count_params(a["psr_encoder"]) / n_pi05 < 0.45


def test_siglip_sees_64px_cameras_natively_16_tokens_each(random_params):
    cfg = pi05_preset("pi05_sim")
    model = Pi05(cfg, remat=False)
    params = random_params(model.abstract_params(), 0)  # init's shapes (what this test checks), no init compile
    assert params["PaliGemma"]["img"]["embedding"]["kernel"].shape == (16, 16, 3, 64)
    assert params["PaliGemma"]["img"]["pos_embedding"].shape == (1, 16, 64)
    rng = np.random.default_rng(0)
    images = {k: jnp.asarray(rng.uniform(-1, 1, (2, 64, 64, 3)), jnp.float32) for k in cfg.image_keys}
    obs = Observation(images=images, image_masks={}, state=jnp.zeros((2, 32)),
                      tokenized_prompt=jnp.zeros((2, 40), jnp.int32), tokenized_prompt_mask=jnp.ones((2, 40), bool))
    pre = preprocess_observation(obs, cfg)
    for k in cfg.image_keys:  # no resize to 224: the pixels reach SigLIP as they are
        np.testing.assert_array_equal(np.asarray(pre.images[k]), np.asarray(images[k]))
    tokens, masks = jax.jit(model.embed_images)(params, pre)
    assert tokens.shape == (2, 3, 16, 64) and bool(masks.all())


def _blob(cy: float, cx: float, n: int = 64, s: float = 1.5) -> np.ndarray:
    y, x = np.mgrid[0:n, 0:n] + 0.5
    g = np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * s * s))
    return np.repeat(g[..., None], 3, -1).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    w = img[..., 0]
    y, x = np.mgrid[0 : w.shape[-2], 0 : w.shape[-1]] + 0.5
    return np.stack([(w * y).sum((-2, -1)) / w.sum((-2, -1)), (w * x).sum((-2, -1)) / w.sum((-2, -1))], -1)


@functools.cache
def _augment_program(geometry: float):
    """The jitted, vmapped crop/rotation chain of one geometry scale (one trace and compile per scale)."""
    return jax.jit(jax.vmap(augmax.Chain(*geometric_transforms(64, 64, geometry)), in_axes=(0, None)))


def _rms_shift_px(geometry: float, cy: float, cx: float, draws: int = 256) -> float:
    image = _blob(cy, cx)
    out = np.asarray(_augment_program(geometry)(jax.random.split(jax.random.key(0), draws), jnp.asarray(image)))
    shift = np.linalg.norm(_centroid(out) - _centroid(image)[None], axis=-1)
    return float(np.sqrt(np.mean(shift**2)))


def test_head_camera_crop_rotation_moves_the_target_beyond_the_tolerance_so_sim_turns_it_off():
    mm_per_px, tolerance_mm = 13.0, 5.0  # head camera at 64 px; the socket's position tolerance
    # openpi's 95% crop (a 0-4 px offset, magnified 64/60) and +-5 deg: at the centre the crop alone gives a
    # shift uniform in [-2.13, 2.13] px per axis (RMS 2.13 * sqrt(2/3 * 3/4 ...)), measured 1.7 px RMS.
    centre, corner = _rms_shift_px(1.0, 32, 32), _rms_shift_px(1.0, 12, 12)
    assert 1.4 < centre < 2.0 and 2.5 < corner < 3.3, (centre, corner)
    assert centre * mm_per_px > 4 * tolerance_mm
    # Scaling it down does not rescue it: a fifth of openpi's still moves the target ~ the tolerance.
    assert _rms_shift_px(0.2, 32, 32) * mm_per_px > 0.8 * tolerance_mm
    # The sim preset's geometry 0: colour jitter only, which is pixelwise and moves nothing.
    assert geometric_transforms(64, 64, 0.0) == []
    cfg = pi05_preset("pi05_sim")
    image = jnp.asarray(_blob(20, 44)[None] * 2 - 1)
    out = augment_image(jax.random.key(1), "base_0_rgb", image, cfg.augment_geometry)
    jitter = jax.vmap(augmax.Chain(augmax.ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5)))(
        jax.random.split(jax.random.key(1), 1), image / 2 + 0.5) * 2 - 1
    np.testing.assert_array_equal(np.asarray(out), np.asarray(jitter))


def test_pi05_source_rule(tmp_path):
    s1, out = tmp_path / "s1", tmp_path / "out"
    ckpt = tmp_path / "ckpt"
    assert pi05_source.choose(ckpt, init=None, out=out, resuming=False, seed=0).kind == "checkpoint"
    assert pi05_source.choose(None, init=None, out=out, resuming=False, seed=3) == pi05_source.Pi05Source("seed", seed=3)
    (out / pi05_source.PI05_PARAMS).mkdir(parents=True)
    assert pi05_source.choose(None, init=None, out=out, resuming=True, seed=3).kind == "run"
    assert pi05_source.choose(None, init=None, out=out, resuming=False, seed=3).kind == "seed"  # a restart redraws
    s1.mkdir()
    with pytest.raises(pi05_source.Pi05SourceError, match="has no pi05_params"):
        pi05_source.choose(None, init=s1, out=out, resuming=False, seed=0)
    (s1 / pi05_source.PI05_PARAMS).mkdir()
    got = pi05_source.choose(None, init=s1, out=out, resuming=True, seed=0)  # Stage 1's, before the run's own
    assert got == pi05_source.Pi05Source("stage1_run", path=s1 / pi05_source.PI05_PARAMS)
    with pytest.raises(pi05_source.Pi05SourceError, match="omit --pi05"):
        pi05_source.choose(ckpt, init=s1, out=out, resuming=False, seed=0)
    with pytest.raises(pi05_source.Pi05SourceError, match="--pi05"):
        pi05_source.choose(None, init=None, out=out, resuming=False, seed=None)


# The `sim` preset one layer deep (pi0.5's Gemma pair and SigLIP, one PSR level): the seed-drawn pi0.5 path
# (no --pi05, 64 px, 16 tokens per camera, the sim's channels) is the preset's, at a fraction of its compile
# time; what Stage 2 --init takes from Stage 1 does not depend on the depth.
SHALLOW = ("pi05.paligemma.depth=1", "pi05.action_expert.depth=1", "pi05.siglip.depth=1",
           "psr.num_modality_layers=0", "psr.num_fusion_layers=1", "psr.num_refinement_layers=0")


def _check_seed_drawn_runs(s1, s2, data, tmp_path, *, batches: int, stride: int):
    """The checks both tests below make on Stage 1's run `s1` (pi0.5 drawn from seed 7) and Stage 2's `s2`
    (--init s1): each names its pi0.5, finite losses, the written pi0.5 is the seed's draw bit for bit (seed
    0's differs), Stage 2's policy is near Stage 1's pi0.5 and far from seed 0's, and `psr eval stage1` /
    `psr eval actions` (as `psr reproduce` calls them) find the pi0.5 in the run. Returns the run's pi0.5
    config."""
    r1, r2 = (json.loads((d / "result.json").read_text()) for d in (s1, s2))
    assert r1["pi05"] == "seed 7" and r2["pi05"] == str(s1.resolve() / pi05_source.PI05_PARAMS)
    assert np.isfinite(r1["final"]["loss"]) and np.isfinite(r2["final"]["loss"])
    cfg = cfg_lib.TrainConfig.from_dict(json.loads((s1 / "config.json").read_text())).pi05  # the run's
    abstract = Pi05(cfg).abstract_params()
    written = flatten_params(load_params(s1 / pi05_source.PI05_PARAMS, abstract))
    redrawn = flatten_params(jax.device_get(pi05_source.draw(cfg, 7, None)))
    for k, v in redrawn.items():  # the file is the seed's draw, bit for bit
        np.testing.assert_array_equal(np.asarray(written[k]), np.asarray(v), err_msg=k)
    other = flatten_params(jax.device_get(pi05_source.draw(cfg, 0, None)))
    assert any(not np.array_equal(other[k], redrawn[k]) for k in redrawn)  # seed 0 would have differed
    # Stage 2's policy: Adam steps of at most ~1e-3 away from Stage 1's pi0.5 (the sim preset: one step at
    # 3e-4; the small setup: the EMA of two, decay 0.8, measured 7.6e-5), far from seed 0's (1.09).
    served = load_policy(r2["policy"]).params
    tuned = flatten_params({k: served[k] for k in abstract})
    assert max(float(np.abs(np.asarray(tuned[k]) - redrawn[k]).max()) for k in redrawn) < 1e-3
    assert max(float(np.abs(np.asarray(tuned[k]) - other[k]).max()) for k in redrawn) > 0.05
    assert cli.main(["eval", "stage1", "--run", str(s1), "--data", str(data), "--batches", str(batches),
                     "--out", str(tmp_path / "s1_eval")]) == 0
    targets = json.loads((tmp_path / "s1_eval" / "stage1.json").read_text())["targets"]
    assert set(targets) == {"ft", "effort", "displacement"} and all(np.isfinite(t["mse"]) for t in targets.values())
    assert cli.main(["eval", "actions", "--policy", r2["policy"], "--data", str(data), "--stride", str(stride),
                     "--out", str(tmp_path / "actions.json")]) == 0
    assert json.loads((tmp_path / "actions.json").read_text())["count"] > 0
    return cfg


# Slow: two `psr train` compiles of the `sim` preset's own programs (64 px SigLIP, the sim's channels),
# ~2 minutes of the default suite. The default suite checks the same seed-drawn pi0.5 path end to end on
# test_train.py's small setup (the test below), whose programs the other training tests compile anyway.
@pytest.mark.slow
def test_stage2_trains_exactly_stage1s_seed_drawn_pi05_in_the_sim_preset(tmp_path):
    """`psr train stage1 --preset sim` (no --pi05) writes its pi0.5; `stage2 --init` fine-tunes those very
    weights (not a redraw of its own seed), one step each on tiny 64 px data (the preset made shallow,
    `SHALLOW`), finite losses."""
    data = tmp_path / "data"
    assert cli.main(["sim", "generate", "--task", "plug_insertion", "--episodes", "2", "--out", str(data),
                     "--image-size", "64", "--heldout-fraction", "0.5"]) == 0
    common = ["--preset", "sim", "--data", str(data), "--steps", "1", "--eval-every", "0", "--save-every", "0",
              "--set", "data.eval_batches=0", "--set", "data.batch_size=2", "--set", "data.prefetch=0",
              "--set", "optimizer.warmup_steps=0", "--set", "optimizer.decay_steps=2",
              *(x for item in SHALLOW for x in ("--set", item))]
    s1, s2 = tmp_path / "s1", tmp_path / "s2"
    assert cli.main(["train", "stage1", *common, "--out", str(s1), "--set", "pi05_seed=7"]) == 0
    # Stage 2's own preset seed is 0; with --init it must still take Stage 1's seed-7 draw.
    assert cli.main(["train", "stage2", *common, "--init", str(s1), "--out", str(s2)]) == 0
    cfg = _check_seed_drawn_runs(s1, s2, data, tmp_path, batches=1, stride=50)
    assert cfg == cfg_lib.apply_overrides(cfg_lib.preset("sim", "stage1"), SHALLOW).pi05
    assert (cfg.action_expert.depth, cfg.image_resolution, cfg.num_image_tokens) == (1, (64, 64), 16)


def test_stage2_trains_exactly_stage1s_seed_drawn_pi05(small_training, tmp_path):
    """The seed-drawn pi0.5 path end to end on test_train.py's small setup (the `sim_tiny` preset with its
    small pi0.5, 32 px): `psr train stage1` without --pi05 and with `pi05_seed=7` writes that draw to its run;
    `stage2 --init` (no --pi05) fine-tunes those very weights, not a redraw of its own seed; `psr eval stage1`
    and `psr eval actions` find the pi0.5 in the run (no --pi05), as `psr reproduce` calls them. The train
    steps are the ones test_train.py and test_train_stage2.py compile (the persistent cache serves them)."""
    from test_train import SMALL_PI05, argv

    setup = small_training
    s1, s2 = tmp_path / "s1", tmp_path / "s2"

    def without_pi05(a: list[str]) -> list[str]:
        i = a.index("--pi05")
        return a[:i] + a[i + 2:]

    assert cli.main(without_pi05(argv(setup, "stage1", s1, "--steps", "2", "--set", "pi05_seed=7"))) == 0
    # Stage 2 has a seed of its own (0, as the `sim` preset sets it); with --init it must still take Stage 1's
    # seed-7 draw.
    a2 = without_pi05(argv(setup, "stage2", s2, "--steps", "2", "--set", "optimizer.ema_decay=0.8",
                           "--set", "pi05_seed=0"))
    a2[a2.index("--init") + 1] = str(s1)
    assert cli.main(a2) == 0
    assert _check_seed_drawn_runs(s1, s2, setup["data"], tmp_path, batches=2, stride=3) == SMALL_PI05
