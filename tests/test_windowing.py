"""Windows against raw episodes by hand-computed indices, edges and masks; normalization; images."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from openpi_bridge.norm_stats import NormStats, compute_norm_stats
from psr_jax.config import get_config
from psr_jax.data.episode import EpisodeError
from psr_jax.data.images import resize_with_pad, to_model_range
from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import (
    WindowConfig,
    get_window_config,
    make_window,
    prepare_episode,
    sensor_window,
)

T, SEED, J = 10, 2, 7
CFG = get_window_config("tiny")  # h = 3, k = 4, p = 4, A = 10, 24 x 24 images


def _curve(t: np.ndarray) -> np.ndarray:
    # Added to the synthetic joint state so that s_{t+p} - s_t varies with t and across joints.
    return 0.01 * np.square(t)[..., None] * (1.0 + 0.5 * np.arange(J))


def _curved(ep):
    return dataclasses.replace(ep, joint_state=(ep.joint_state + _curve(np.arange(ep.num_steps))).astype(np.float32))


def _raw(field: str, t: int) -> np.ndarray:
    """The test episode's values at step t, from its closed form (psr_jax/data/synthetic.py, + `_curve`)."""
    c = np.arange(12 if field == "ft" else J)
    slope, offset = {"ft": (0.01, 0.1), "joint_state": (0.02, -0.3), "joint_effort": (-0.03, 0.2), "action": (0.04, 0.5)}[field]
    x = np.float32(SEED + slope * t + offset * c)
    if field == "joint_state":
        x = np.float32(x + _curve(np.asarray(t)))
    return x.astype(np.float64)


def _disp_stats(*episodes, p: int) -> NormStats:
    # Paper: q01/q99 of the raw s_{t+p} - s_t over the training windows with t+p inside the episode.
    d = np.concatenate([ep.joint_state[p:].astype(np.float64) - ep.joint_state[:-p] for ep in episodes])
    q01, q99 = np.quantile(d, [0.01, 0.99], axis=0)
    return NormStats(mean=d.mean(0), std=d.std(0), q01=q01, q99=q99)


@pytest.fixture(scope="module")
def setup():
    ep = _curved(synthetic_episode("plug_insertion", SEED, T))
    other = _curved(synthetic_episode("plug_insertion", 5, 12))
    stats = {key: compute_norm_stats(np.concatenate([getattr(ep, f), getattr(other, f)]), key=key) for f, key in NORM_KEYS.items()}
    stats["displacement_p4"] = _disp_stats(ep, other, p=4)
    stats["displacement_p6"] = _disp_stats(ep, other, p=6)
    return ep, TaskNormalizer({"plug_insertion": stats}), stats


def _qn(x: np.ndarray, s: NormStats) -> np.ndarray:
    # ARCHITECTURE.md contract 8, written out independently of the implementation.
    return (x - s.q01) / (s.q99 - s.q01 + 1e-6) * 2 - 1


def _pad(x: np.ndarray, n: int = 10) -> np.ndarray:
    return np.concatenate([x, np.zeros(n - x.shape[-1])])


@pytest.mark.parametrize("pad", ["edge", "zero"])
@pytest.mark.parametrize("t", [0, 1, 5, 6, 7, 9])
def test_window_by_hand(setup, t, pad):
    ep, norm, st = setup
    cfg = CFG.replace(pad=pad)
    w = sensor_window(prepare_episode(ep, norm, cfg), t, cfg)
    # History frames t-2, t-1, t; frames before step 0 are masked.
    hist = [t - 2, t - 1, t]
    np.testing.assert_array_equal(w["history_mask"], [i >= 0 for i in hist])
    for row, i in enumerate(hist):
        src = max(i, 0) if pad == "edge" else i
        if src < 0:
            want_ft, want_js, want_eff = np.zeros(12), np.zeros(10), np.zeros(7)
        else:
            want_ft = _qn(_raw("ft", src), st["ft"])
            want_js = _pad(_qn(_raw("joint_state", src), st["state"]))
            want_eff = _qn(_raw("joint_effort", src), st["joint_effort"])
        np.testing.assert_allclose(w["ft_history"][row], want_ft, atol=2e-6, err_msg=f"ft row {row}")
        np.testing.assert_allclose(w["joint_state_history"][row], want_js, atol=2e-6)
        np.testing.assert_allclose(w["joint_effort_history"][row], want_eff, atol=2e-6)
    np.testing.assert_array_equal(w["joint_mask"], [True] * 7 + [False] * 3)
    np.testing.assert_array_equal(w["action_mask"], [True] * 7 + [False] * 3)
    np.testing.assert_allclose(w["state"], _pad(_qn(_raw("joint_state", t), st["state"])), atol=2e-6)
    # Actions t..t+3, valid while <= 9.
    np.testing.assert_array_equal(w["action_pad_mask"], [t + i <= 9 for i in range(4)])
    for i in range(4):
        src = min(t + i, 9) if pad == "edge" else t + i
        want = _pad(_qn(_raw("action", src), st["actions"])) if src <= 9 else np.zeros(10)
        np.testing.assert_allclose(w["actions"][i], want, atol=2e-6, err_msg=f"action {i}")
    # Future t+1..t+4.
    np.testing.assert_array_equal(w["future_mask"], [t + 1 + i <= 9 for i in range(4)])
    for i in range(4):
        src = min(t + 1 + i, 9) if pad == "edge" else t + 1 + i
        ok = src <= 9
        np.testing.assert_allclose(w["future_ft"][i], _qn(_raw("ft", src), st["ft"]) if ok else np.zeros(12), atol=2e-6)
        np.testing.assert_allclose(w["future_effort"][i], _qn(_raw("joint_effort", src), st["joint_effort"]) if ok else np.zeros(7), atol=2e-6)
    # Displacement: raw s_{t+4} - s_t normalized with its own q01/q99 (not a difference of normalized
    # states); masked entirely when t + 4 > 9, where "zero" padding writes 0.
    end = t + 4 if t + 4 <= 9 else 9
    want = _pad(_qn(_raw("joint_state", end) - _raw("joint_state", t), st["displacement_p4"]))
    if pad == "zero" and t + 4 > 9:
        want = np.zeros(10)
    np.testing.assert_allclose(w["displacement"], want, atol=2e-5)
    np.testing.assert_array_equal(w["displacement_mask"], np.array([True] * 7 + [False] * 3) & (t + 4 <= 9))
    np.testing.assert_allclose(w["displacement_zero"], _pad(_qn(np.zeros(J), st["displacement_p4"])), atol=2e-6)
    for key, shape in {"ft_history": (3, 12), "joint_state_history": (3, 10), "actions": (4, 10), "future_ft": (4, 12),
                       "future_effort": (4, 7), "displacement": (10,), "state": (10,)}.items():
        assert w[key].shape == shape and w[key].dtype == np.float32, key


def test_sizes_come_from_the_config(setup):
    ep, norm, _ = setup
    cfg = WindowConfig(history=5, action_horizon=2, prediction_horizon=6, action_dim=16, effort_dim=9)
    w = sensor_window(prepare_episode(ep, norm, cfg), 3, cfg)
    assert w["ft_history"].shape == (5, 12) and w["actions"].shape == (2, 16) and w["future_ft"].shape == (6, 12)
    assert w["joint_effort_history"].shape == (5, 9) and w["future_effort"].shape == (6, 9)
    np.testing.assert_array_equal(w["future_effort"][:, 7:], 0)
    np.testing.assert_array_equal(w["history_mask"], [False, True, True, True, True])
    paper = WindowConfig.from_psr(get_config("paper"))
    assert (paper.history, paper.action_horizon, paper.prediction_horizon, paper.action_dim, paper.effort_dim) == (12, 30, 30, 32, 20)
    assert paper.required_steps == 31
    with pytest.raises(ValueError, match="Did you mean 'tiny'"):
        get_window_config("tinny")


def test_normalization_round_trip(setup):
    ep, norm, _ = setup
    w = sensor_window(prepare_episode(ep, norm, CFG), 2, CFG)
    raw = norm.unnormalize_actions("plug_insertion", w["actions"])
    assert raw.shape == (4, 7)
    np.testing.assert_allclose(raw, ep.action[2:6], atol=1e-5)
    # The same statistics are used for the history, the targets and live (evaluation) observations.
    live = norm.normalize("plug_insertion", "ft", ep.ft[2])
    np.testing.assert_array_equal(live, w["ft_history"][2])  # window at t = 2: history frames 0, 1, 2
    np.testing.assert_array_equal(live, sensor_window(prepare_episode(ep, norm, CFG), 1, CFG)["future_ft"][0])
    with pytest.raises(ValueError, match="at least 7 channels"):
        norm.unnormalize_actions("plug_insertion", w["actions"][:, :5])


def test_episode_shorter_than_horizon(setup):
    _, norm, _ = setup
    short = synthetic_episode("plug_insertion", 1, 4)  # tiny needs max(k, p + 1) = 5
    with pytest.raises(EpisodeError, match=r"key 'steps': episode has 4 steps, shorter than the horizon: windows need at least 5"):
        prepare_episode(short, norm, CFG)


def test_mismatched_norm_stats(setup):
    ep, _, stats = setup
    bad = dict(stats, ft=compute_norm_stats(ep.ft[:, :6], key="ft"))
    with pytest.raises(EpisodeError, match=r"episode 'plug_insertion/seed=2', key 'norm_stats/plug_insertion/ft': mismatched norm stats: 6 channels, the episode's ft has 12"):
        prepare_episode(ep, TaskNormalizer({"plug_insertion": bad}), CFG)
    with pytest.raises(EpisodeError, match="no norm stats for task 'plug_insertion'"):
        prepare_episode(ep, TaskNormalizer({"board_wiping": stats}), CFG)
    missing = {k: v for k, v in stats.items() if k != "state"}
    with pytest.raises(EpisodeError, match=r"key 'norm_stats/plug_insertion/state': missing"):
        prepare_episode(ep, TaskNormalizer({"plug_insertion": missing}), CFG)


def test_displacement_stats_belong_to_the_horizon(setup):
    """The target's stats are those of its own p; a normalizer without them refuses (never another p's)."""
    ep, norm, stats = setup
    cfg6 = CFG.replace(prediction_horizon=6)
    w = sensor_window(prepare_episode(ep, norm, cfg6), 1, cfg6)
    want = _pad(_qn(_raw("joint_state", 7) - _raw("joint_state", 1), stats["displacement_p6"]))
    np.testing.assert_allclose(w["displacement"], want, atol=2e-5)
    only4 = TaskNormalizer({"plug_insertion": {k: v for k, v in stats.items() if k != "displacement_p6"}})
    with pytest.raises(EpisodeError, match=r"key 'norm_stats/plug_insertion/displacement_p6': no displacement stats "
                                           r"for prediction horizon p=6 \(have \['displacement_p4'\]\)"):
        prepare_episode(ep, only4, cfg6)
    # Computing them from the (training) episodes gives exactly the stats of the paper's definition.
    other = _curved(synthetic_episode("plug_insertion", 5, 12))
    computed = only4.with_displacement_stats([ep, other], 6).stats["plug_insertion"]["displacement_p6"]
    assert computed.allclose(stats["displacement_p6"], atol=1e-6)
    assert only4.with_displacement_stats([ep], 4) is only4  # present for p = 4: kept


def test_too_many_joints_for_the_model():
    ep = synthetic_episode("t", 0, 8, joint_dim=12)
    stats = {key: compute_norm_stats(getattr(ep, f), key=key) for f, key in NORM_KEYS.items()}
    stats["displacement_p4"] = compute_norm_stats(ep.joint_state[4:] - ep.joint_state[:-4], key="d")
    with pytest.raises(EpisodeError, match=r"key 'steps/observation/joint_state': 12 channels do not fit the model's action_dim 10"):
        prepare_episode(ep, TaskNormalizer({"t": stats}), CFG)


def test_window_images(setup):
    ep, norm, _ = setup
    w = make_window(ep, 6, norm, CFG)
    for cam in ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"):
        img = w["images"][cam]
        assert img.shape == (24, 24, 3) and img.dtype == np.float32 and w["image_masks"][cam]
        want = to_model_range(resize_with_pad(ep.images[cam][6], 24, 24))
        np.testing.assert_array_equal(img, want)
        assert -1.0 <= img.min() and img.max() <= 1.0
    # Pixel (0, 0) of camera 0 at step 6 is 6 (the synthetic image), and the resize keeps the corner.
    assert w["images"]["base_0_rgb"][0, 0, 0] == np.float32(6 / 255 * 2 - 1)


def test_resize_with_pad_matches_openpi_jax():
    import jax
    import jax.numpy as jnp

    def openpi_resize_with_pad(img, height, width):
        # openpi shared/image_tools.resize_with_pad, uint8 branch, spelled out with jax.image.resize.
        h, w = img.shape[-3:-1]
        ratio = max(w / width, h / height)
        rh, rw = int(h / ratio), int(w / ratio)
        r = jax.image.resize(jnp.asarray(img), (*img.shape[:-3], rh, rw, 3), method="linear")
        r = np.asarray(jnp.round(r).clip(0, 255).astype(jnp.uint8))
        ph, eh = divmod(height - rh, 2)
        pw, ew = divmod(width - rw, 2)
        return np.pad(r, [(0, 0)] * (img.ndim - 3) + [(ph, ph + eh), (pw, pw + ew), (0, 0)])

    rng = np.random.default_rng(0)
    for shape, size in [((2, 48, 64, 3), (32, 32)), ((1, 20, 12, 3), (30, 30)), ((2, 32, 32, 3), (32, 32)), ((1, 50, 50, 3), (32, 32))]:
        img = rng.integers(0, 256, shape, dtype=np.uint8)
        ours, ref = resize_with_pad(img, *size), openpi_resize_with_pad(img, *size)
        assert ours.shape == ref.shape == (shape[0], *size, 3)
        diff = np.abs(ours.astype(int) - ref.astype(int))
        # XLA sums the float32 products in another order (measured: 9 of 2,700 values for 20x12 -> 30x18,
        # ~1e-4 of them for 128 -> 224): a value sitting on .5 then rounds one level apart; nothing more.
        assert diff.max() <= 1 and (diff > 0).mean() < 5e-3, (shape, diff.max(), (diff > 0).mean())
    # Non-square input: centred, black (-1 after the range map) bars left and right.
    img = np.full((20, 10, 3), 255, np.uint8)
    out = to_model_range(resize_with_pad(img, 30, 30))
    np.testing.assert_array_equal(out[:, :7], -1.0)
    np.testing.assert_array_equal(out[:, 7:22], 1.0)
    np.testing.assert_array_equal(out[:, 22:], -1.0)
