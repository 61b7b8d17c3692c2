"""Delta actions (openpi's convention, `psr_jax.data.delta_actions`) and a task's input channel config.

Fast: the delta <-> absolute conversion is exact (masks shorter than the action, grippers untouched,
channels without a joint state); the delta stats against hand-computed quantiles; a window's action
targets are the normalized deltas; the dataset manifest records the mask, the action space and the
channel config (absent: all False, "joint", none); the run config resolves them from the dataset and
round-trips them through config.json; masked input channels change neither the windows' real inputs,
the prompt, nor the PSR encoder's output, bit for bit.
"""

from __future__ import annotations

import json
import types

import jax
import numpy as np
import pytest
from psr_train import config as cfg_lib

from openpi_bridge.norm_stats import compute_norm_stats, quantile_normalize
from psr_jax import params as params_lib
from psr_jax.config import get_config
from psr_jax.data.delta_actions import (
    chunk_deltas,
    compute_delta_stats,
    delta_key,
    effective_action_stats,
    resolve_mask,
    to_absolute,
    to_delta,
)
from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import WindowConfig, prepare_episode, sensor_window, tokenize
from psr_jax.encoder import PSREncoder

# ------------------------------------------------------------------------------------------ conversion


def test_delta_and_absolute_are_exact_inverses_with_grippers_and_padding_untouched():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(2, 4, 6)).astype(np.float32)  # B = 2, k = 4, six action channels
    s = rng.normal(size=(2, 5)).astype(np.float32)  # J = 5 joint states: action channel 5 has none
    mask = [True, True, False, True]  # shorter than the action: channels 4, 5 absolute
    d = to_delta(a, s, mask)
    a64, s64 = a.astype(np.float64), s.astype(np.float64)
    for c in (0, 1, 3):
        np.testing.assert_array_equal(d[..., c], a64[..., c] - s64[:, None, c])
    for c in (2, 4, 5):  # the gripper (2) and the padded tail: bit for bit the absolute values
        np.testing.assert_array_equal(d[..., c], a64[..., c])
    np.testing.assert_array_equal(to_absolute(d, s, mask), a64)  # exact, not approximately
    np.testing.assert_array_equal(to_absolute(d, s, mask).astype(np.float32), a)
    np.testing.assert_array_equal(to_delta(a, s, None), a64)  # no mask: absolute
    np.testing.assert_array_equal(to_delta(a, s, [False] * 6), a64)
    np.testing.assert_array_equal(resolve_mask(mask, 6), [True, True, False, True, False, False])
    with pytest.raises(ValueError, match="no joint state"):
        resolve_mask([False] * 5 + [True], 6, 5)
    with pytest.raises(ValueError, match="7 entries for 6"):
        resolve_mask([True] * 7, 6)


def test_delta_stats_are_the_hand_computed_quantiles_of_the_chunk_deltas():
    actions = np.array([[1.0, 10.0], [2.0, 20.0], [4.0, 40.0]], np.float32)
    state = np.array([[0.5, 7.0], [1.0, 8.0], [3.0, 9.0]], np.float32)
    # k = 2: a[t] - s[t] (t = 0, 1, 2) and a[t+1] - s[t] (t = 0, 1); channel 0: 0.5, 1, 1, 1.5, 3
    np.testing.assert_array_equal(np.sort(chunk_deltas(actions, state, 2)[:, 0]), [0.5, 1.0, 1.0, 1.5, 3.0])
    stats = compute_delta_stats([(actions, state)], 2, task="t")
    # channel 1: 3, 12, 31, 13, 32; sorted 3, 12, 13, 31, 32
    assert stats.mean.tolist() == pytest.approx([1.4, 18.2])
    assert stats.std.tolist() == pytest.approx([np.sqrt(0.74), np.sqrt(np.mean((np.array([3, 12, 13, 31, 32]) - 18.2) ** 2))])
    # np.quantile, linear: position 0.01 * 4 = 0.04 and 0.99 * 4 = 3.96 of the sorted values
    assert stats.q01.tolist() == pytest.approx([0.5 + 0.04 * 0.5, 3 + 0.04 * 9])
    assert stats.q99.tolist() == pytest.approx([1.5 + 0.96 * 1.5, 31 + 0.96 * 1])
    absolute = compute_norm_stats(actions)
    picked = effective_action_stats(absolute, stats, [True, False])
    assert picked.q01.tolist() == [stats.q01[0], absolute.q01[1]] and picked.q99.tolist() == [stats.q99[0], absolute.q99[1]]
    assert effective_action_stats(absolute, None, [False, False]) is absolute
    assert delta_key(30) == "actions_delta_k30"


def _normalizer(ep, k, p):
    norm = TaskNormalizer({ep.task: {key: compute_norm_stats(getattr(ep, f)) for f, key in NORM_KEYS.items()}})
    return norm.with_displacement_stats([ep], p).with_delta_stats([ep], k)


def test_window_targets_are_normalized_deltas_from_the_state_at_t():
    ep = synthetic_episode("plug_insertion", 3, 12, joint_dim=4)
    ep = ep.__class__(**{**ep.__dict__, "action": ep.action + np.sin(np.arange(12))[:, None].astype(np.float32)})
    mask = (True, True, False)  # channel 3 (padded False) and channel 2 absolute, as a gripper
    cfg = WindowConfig(history=3, action_horizon=4, prediction_horizon=4, action_dim=6, image_size=(8, 8))
    delta_cfg = cfg.replace(delta_action_mask=mask)
    norm = _normalizer(ep, 4, 4)
    stats = norm.action_stats(ep.task, resolve_mask(mask, 4), 4)
    assert norm.task_stats(ep.task)[delta_key(4)].num_channels == 4
    absolute = sensor_window(prepare_episode(ep, norm, cfg), 9, cfg)
    w = sensor_window(prepare_episode(ep, norm, delta_cfg), 9, delta_cfg)
    steps = np.minimum(9 + np.arange(4), 11)  # edge-padded past the end (action_pad_mask False there)
    want = np.asarray(ep.action, np.float64)[steps] - np.where(resolve_mask(mask, 4), ep.joint_state[9], 0.0)
    np.testing.assert_allclose(w["actions"][:, :4], quantile_normalize(want, stats), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(w["actions"][:, 2:], absolute["actions"][:, 2:])  # absolute channels, padding
    np.testing.assert_array_equal(w["action_pad_mask"], [True, True, True, False])
    for key in ("state", "joint_state_history", "ft_history"):  # inputs do not change
        np.testing.assert_array_equal(w[key], absolute[key])
    # the inverse: unnormalize + the raw state at t gives the absolute targets back
    back = to_absolute(norm.unnormalize_actions(ep.task, w["actions"], delta_mask=resolve_mask(mask, 4), horizon=4),
                       ep.joint_state[9], resolve_mask(mask, 4))
    np.testing.assert_allclose(back, ep.action[steps], rtol=0, atol=1e-5)
    with pytest.raises(Exception, match="actions_delta_k5"):  # another k without its stats: a named error
        prepare_episode(ep, norm, delta_cfg.replace(action_horizon=5))


# ------------------------------------------------------------------------------------------ dataset and run config


def test_dataset_manifest_records_mask_space_and_channel_config(tmp_path):
    from psr_jax.data.rlds import MANIFEST, TRAIN, RLDSDataset, write_dataset

    eps = [synthetic_episode("plug_insertion", s, 12, joint_dim=4) for s in range(3)]
    masks = {"plug_insertion": {"ft": [False] * 6 + [True] * 6, "joint_state": [False, True, True, True]}}
    out = write_dataset(tmp_path / "ds", iter(eps), name="synthetic", heldout_fraction=0.34,
                        delta_action_mask=[True, True, True], action_space="joint", input_channel_masks=masks,
                        delta_action_horizons=(4,))
    ds = RLDSDataset(out)
    np.testing.assert_array_equal(ds.delta_action_mask, [True, True, True, False])
    assert ds.action_space == "joint"
    np.testing.assert_array_equal(ds.input_channel_masks("plug_insertion")["ft"], np.arange(12) >= 6)
    train = list(ds.episodes(TRAIN))
    want = compute_delta_stats([(e.action, e.joint_state) for e in train], 4)
    assert ds.norm_stats("plug_insertion")[delta_key(4)].allclose(want, rtol=1e-6, atol=1e-6)
    manifest = json.loads((out / MANIFEST).read_text())
    for key in ("delta_action_mask", "action_space", "input_channel_masks"):  # a dataset written before them
        manifest.pop(key)
    (out / MANIFEST).write_text(json.dumps(manifest))
    old = RLDSDataset(out)
    assert not old.delta_action_mask.any() and old.action_space == "joint"
    assert old.input_channel_masks("plug_insertion") is None


def test_run_config_resolves_the_datasets_mask_and_round_trips_it():
    ds = types.SimpleNamespace(delta_action_mask=np.array([True] * 6 + [False] + [True] * 6 + [False]),
                               action_space="joint", spec=types.SimpleNamespace(action_dim=14, joint_dim=14))
    base = cfg_lib.preset("sim_tiny", "stage2")
    assert base.data.delta_action_mask is None and base.data.action_space is None  # the dataset's
    resolved = cfg_lib.resolve_data(base, ds)
    assert resolved.data.delta_action_mask == tuple(ds.delta_action_mask.tolist())
    assert resolved.data.action_space == "joint"
    again = cfg_lib.TrainConfig.from_dict(json.loads(json.dumps(resolved.to_dict())))
    assert again == resolved and cfg_lib.config_differences(resolved.to_dict(), again.to_dict()) == []
    over = cfg_lib.apply_overrides(base, ["data.delta_action_mask=true,false,true"])
    assert cfg_lib.resolve_data(over, ds).data.delta_action_mask == (True, False, True) + (False,) * 11
    absolute = cfg_lib.resolve_data(cfg_lib.apply_overrides(base, ["data.delta_action_mask=()"]), ds)
    assert absolute.data.delta_action_mask == ()
    # a config.json written before delta actions (no such fields) resumes as the absolute, "joint" run it was
    old = absolute.to_dict()
    for key in ("delta_action_mask", "action_space", "input_channel_masks"):
        old["data"].pop(key)
    assert cfg_lib.config_differences(old, absolute.to_dict()) == []
    assert cfg_lib.config_differences(old, resolved.to_dict()) != []
    with pytest.raises(cfg_lib.ConfigError, match="no joint state"):
        cfg_lib.resolve_data(cfg_lib.apply_overrides(base, ["data.delta_action_mask=" + ",".join(["true"] * 14)]),
                             types.SimpleNamespace(**{**ds.__dict__, "spec": types.SimpleNamespace(action_dim=14,
                                                                                                 joint_dim=12)}))


def test_sim_generate_writes_the_arm_joint_mask_and_the_idle_arm_channel_config():
    from psr_eval.sim.generate import dataset_fields

    f = dataset_fields("plug_insertion")
    arms = [True] * 6 + [False] + [True] * 6 + [False]  # left arm, left gripper, right arm, right gripper
    assert f["delta_action_mask"] == arms and f["action_space"] == "joint"
    masks = f["input_channel_masks"]["plug_insertion"]  # the right arm works, the left only holds its pose
    assert masks == {"ft": [False] * 6 + [True] * 6, "joint_state": [False] * 7 + [True] * 7,
                     "joint_effort": [False] * 7 + [True] * 7}
    assert dataset_fields("board_wiping")["input_channel_masks"]["board_wiping"]["ft"] == [True] * 12
    assert dataset_fields("plug_insertion", "tcp_delta")["delta_action_mask"] == [False] * 14


# ------------------------------------------------------------------------------------------ channel config


def test_masked_input_channels_change_nothing_bit_for_bit():
    """Two episodes that differ only in the idle arm's channels give identical real inputs, prompt and
    encoder output; without the channel config they differ."""
    a = synthetic_episode("plug_insertion", 0, 12, joint_dim=14)
    rng = np.random.default_rng(1)
    b = a.__class__(**{**a.__dict__,
                       "ft": np.concatenate([rng.normal(size=(12, 6)), a.ft[:, 6:]], 1).astype(np.float32),
                       "joint_state": np.concatenate([rng.normal(size=(12, 7)), a.joint_state[:, 7:]], 1).astype(np.float32),
                       "joint_effort": np.concatenate([rng.normal(size=(12, 7)), a.joint_effort[:, 7:]], 1).astype(np.float32)})
    from psr_eval.sim.generate import input_channel_masks

    masks = input_channel_masks("plug_insertion")
    # One encoder layer of each kind (modality-independent, fusion, refinement) and 4 image tokens per camera:
    # every path the channel masks could leak through, at half the tiny preset's compile.
    psr = get_config("tiny").replace(ft_channels=12, effort_channels=14, action_dim=16, image_tokens_per_camera=4,
                                     num_modality_layers=1, num_fusion_layers=1, num_refinement_layers=1)
    cfg = WindowConfig.from_psr(psr, image_size=(8, 8))
    norm = TaskNormalizer({a.task: {k: compute_norm_stats(np.concatenate([getattr(a, f), getattr(b, f)]))
                                    for f, k in NORM_KEYS.items()}}).with_displacement_stats([a, b], cfg.prediction_horizon)
    enc = PSREncoder(psr)
    encode = jax.jit(enc.apply)  # one compile for the four runs below (op by op, every op compiles alone)
    params = params_lib.init_encoder_params(psr, jax.random.key(0, impl="rbg"))  # rbg: a faster init compile
    tokens = np.random.default_rng(2).normal(size=(1, psr.num_cameras, psr.image_tokens_per_camera,
                                                   psr.image_token_width)).astype(np.float32)
    tok = lambda prompt, state: (np.round(np.asarray(state) * 100).astype(np.int32), np.ones(len(state), bool))  # noqa: E731

    def run(ep, m):
        streams = prepare_episode(ep, norm, cfg, m)
        w = sensor_window(streams, 6, cfg)
        out = encode(params, tokens, np.ones((1, psr.num_cameras), bool),
                     *(w[k][None] for k in ("ft_history", "joint_state_history", "joint_effort_history",
                                            "history_mask", "joint_mask")),
                     ft_mask=w["ft_mask"][None], effort_mask=w["effort_mask"][None])
        return w, tokenize(streams, w["state"], tok), [out.z, out.z_mask]

    (wa, pa, za), (wb, pb, zb) = run(a, masks), run(b, masks)
    np.testing.assert_array_equal(wa["ft_mask"], np.arange(12) >= 6)
    np.testing.assert_array_equal(wa["joint_mask"], (np.arange(16) >= 7) & (np.arange(16) < 14))
    np.testing.assert_array_equal(wa["effort_mask"], np.arange(14) >= 7)
    np.testing.assert_array_equal(pa["tokenized_prompt"], pb["tokenized_prompt"])  # the state the prompt shows
    np.testing.assert_array_equal(wa["ft_history"][:, 6:], wb["ft_history"][:, 6:])  # the working arm's: the same
    assert not np.array_equal(wa["ft_history"][:, :6], wb["ft_history"][:, :6])  # the data keeps the idle arm's
    for x, y in zip(za, zb, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # the very same episodes without the channel config: the idle arm's channels do reach the encoder
    (_, _, z_all_a), (_, _, z_all_b) = run(a, None), run(b, None)
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(z_all_a, z_all_b, strict=True))


def test_import_mapping_chooses_the_mask_space_and_channel_config():
    from psr_jax.data.mapping import ImportMapping, MappingError

    base = {"task": "peg", "cameras": {"base_0_rgb": "image"}, "joint_state": ["state"], "action": ["action"]}
    m = ImportMapping.from_dict({**base, "delta_action_mask": [True, True, False], "action_space": "joint",
                                 "input_channel_masks": {"ft": [False, True]}})
    assert m.delta_action_mask == (True, True, False) and m.action_space == "joint"
    assert m.input_channel_masks == {"ft": (False, True)}
    plain = ImportMapping.from_dict(base)  # absent: absolute, joint space, every channel
    assert plain.delta_action_mask == () and plain.action_space == "joint" and plain.input_channel_masks is None
    for bad, where in (({"delta_action_mask": [1, 0]}, "delta_action_mask"), ({"action_space": "cartesian"}, "action_space"),
                       ({"input_channel_masks": {"camera": [True]}}, "input_channel_masks")):
        with pytest.raises(MappingError, match=where):
            ImportMapping.from_dict({**base, **bad})
