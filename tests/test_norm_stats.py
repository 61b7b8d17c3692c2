"""openpi_bridge.norm_stats: openpi's norm_stats.json layout and quantile normalization."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from openpi_bridge import norm_stats as ns

# What openpi's `normalize.save` writes (pydantic `model_dump_json(indent=2)`) for these stats; written out
# by hand so that the test does not depend on openpi. `actions` has z-score stats only (q01/q99 null).
_OPENPI_TEXT = """{
  "norm_stats": {
    "state": {
      "mean": [
        0.5,
        -1.25
      ],
      "std": [
        1.0,
        0.125
      ],
      "q01": [
        -2.0,
        -1.5
      ],
      "q99": [
        2.0,
        0.5
      ]
    },
    "actions": {
      "mean": [
        0.0
      ],
      "std": [
        1.0
      ],
      "q01": null,
      "q99": null
    }
  }
}"""


def _stats() -> dict[str, ns.NormStats]:
    return {
        "state": ns.NormStats(mean=[0.5, -1.25], std=[1.0, 0.125], q01=[-2.0, -1.5], q99=[2.0, 0.5]),
        "actions": ns.NormStats(mean=[0.0], std=[1.0]),
    }


def test_serialize_matches_openpi_text_and_reads_it_back(tmp_path):
    assert ns.serialize_norm_stats(_stats()) == _OPENPI_TEXT
    (tmp_path / "norm_stats.json").write_text(_OPENPI_TEXT)
    loaded = ns.load_norm_stats(tmp_path)
    assert list(loaded) == ["state", "actions"]
    np.testing.assert_array_equal(loaded["state"].q99, [2.0, 0.5])
    assert loaded["state"].q01.dtype == np.float64
    assert loaded["actions"].q01 is None and not loaded["actions"].has_quantiles


def test_save_load_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    stats = {"ft": ns.compute_norm_stats(rng.normal(size=(500, 12)).astype(np.float32))}
    written = ns.save_norm_stats(tmp_path / "task_a", stats)
    assert written == tmp_path / "task_a" / "norm_stats.json"
    assert sorted(p.name for p in written.parent.iterdir()) == ["norm_stats.json"]  # no temp file left
    raw = json.loads(written.read_text())
    assert list(raw) == ["norm_stats"] and list(raw["norm_stats"]["ft"]) == ["mean", "std", "q01", "q99"]
    back = ns.load_norm_stats(written)  # the file path works as well as its directory
    for field in ("mean", "std", "q01", "q99"):
        np.testing.assert_array_equal(getattr(back["ft"], field), getattr(stats["ft"], field))


def test_compute_norm_stats_exact_quantiles():
    x = np.stack([np.arange(101.0), -2.0 * np.arange(101.0)], axis=-1).reshape(101, 1, 2)
    s = ns.compute_norm_stats(x)
    np.testing.assert_allclose(s.q01, [1.0, -198.0])
    np.testing.assert_allclose(s.q99, [99.0, -2.0])
    np.testing.assert_allclose(s.mean, [50.0, -100.0])
    np.testing.assert_allclose(s.std, [np.arange(101.0).std(), 2 * np.arange(101.0).std()])
    with pytest.raises(ValueError, match=r"ft: non-finite value nan at sample 3, channel 1"):
        bad = np.zeros((5, 2))
        bad[3, 1] = np.nan
        ns.compute_norm_stats(bad, key="ft")


def test_quantile_normalize_values_and_inverse_numpy():
    s = _stats()["state"]
    x = np.array([[-2.0, -1.5], [2.0, 0.5], [0.0, -0.5], [4.0, -3.5]], dtype=np.float32)
    y = ns.quantile_normalize(x, s, key="state")
    assert y.dtype == np.float32
    # By hand: q01 -> -1, q99 -> 1 - 2e-6 / (range + 1e-6), midpoint -> ~0, beyond the range -> beyond +-1.
    expected = np.array(
        [
            [-1.0, -1.0],
            [4.0 / (4.0 + 1e-6) * 2 - 1, 2.0 / (2.0 + 1e-6) * 2 - 1],
            [2.0 / (4.0 + 1e-6) * 2 - 1, 1.0 / (2.0 + 1e-6) * 2 - 1],
            [6.0 / (4.0 + 1e-6) * 2 - 1, -2.0 / (2.0 + 1e-6) * 2 - 1],
        ]
    )
    np.testing.assert_allclose(y, expected.astype(np.float32), rtol=0, atol=0)
    np.testing.assert_allclose(ns.quantile_unnormalize(y, s), x, rtol=0, atol=1e-6)
    # float64 data stays float64 and inverts to rounding; integer data becomes float32.
    x64 = np.random.default_rng(1).normal(size=(3, 7, 2))
    np.testing.assert_allclose(ns.quantile_unnormalize(ns.quantile_normalize(x64, s), s), x64, atol=1e-12)
    assert ns.quantile_normalize(np.array([[1, 0]]), s).dtype == np.float32


def test_quantile_normalize_jax_inside_jit_matches_numpy():
    s = _stats()["state"]
    x = np.random.default_rng(2).normal(size=(4, 5, 2)).astype(np.float32)
    y_jax = jax.jit(lambda a: ns.quantile_normalize(a, s))(jnp.asarray(x))
    assert isinstance(y_jax, jax.Array) and y_jax.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y_jax), ns.quantile_normalize(x, s), rtol=0, atol=1e-6)
    back = ns.quantile_unnormalize(y_jax, s)
    np.testing.assert_allclose(np.asarray(back), x, rtol=0, atol=1e-6)


def test_channel_mismatch_and_missing_quantiles_name_the_key():
    stats = _stats()
    with pytest.raises(
        ValueError, match=r"'state': channel count mismatch: data has 3 channels .* norm stats have 2"
    ):
        ns.quantile_normalize(np.zeros((4, 3)), stats["state"], key="state")
    with pytest.raises(ValueError, match=r"'state': channel count mismatch: data has 1 channels"):
        ns.quantile_unnormalize(jnp.zeros((1,)), stats["state"], key="state")
    with pytest.raises(ValueError, match=r"'actions': norm stats have no q01/q99"):
        ns.quantile_normalize(np.zeros((4, 1)), stats["actions"], key="actions")


def test_tree_normalize_uses_slash_paths_and_is_strict():
    s = {"obs/ft": ns.NormStats(mean=[0.0], std=[1.0], q01=[0.0], q99=[2.0])}
    data = {"obs": {"ft": np.array([[1.0]]), "img": np.ones((2, 2))}, "other": np.array([5.0])}
    out = ns.normalize_tree(data, s)
    np.testing.assert_allclose(out["obs"]["ft"], [[1.0 / (2.0 + 1e-6) * 2 - 1]])
    assert out["obs"]["img"] is data["obs"]["img"] and out["other"] is data["other"]
    np.testing.assert_allclose(ns.unnormalize_tree(out, s)["obs"]["ft"], [[1.0]], atol=1e-12)
    with pytest.raises(KeyError, match=r"\['obs/ft'\] not found in the data"):
        ns.normalize_tree({"obs": {"img": 0}}, s)
    with pytest.raises(ValueError, match=r"'obs/ft': channel count mismatch: data has 4 channels"):
        ns.normalize_tree({"obs": {"ft": np.zeros((2, 4))}}, s)


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"norm stats file not found: .*nowhere/norm_stats.json"):
        ns.load_norm_stats(tmp_path / "nowhere")
    bad = tmp_path / "bad.json"
    bad.write_text('{"state": {}}')
    with pytest.raises(ValueError, match=r'bad.json: expected \{"norm_stats"'):
        ns.load_norm_stats(bad)
    bad.write_text('{"norm_stats": {"state": {"mean": [1.0, 2.0], "std": [1.0]}}}')
    with pytest.raises(
        ValueError, match=r"bad.json: norm_stats\['state'\]: NormStats.std: shape \(1,\) differs"
    ):
        ns.load_norm_stats(bad)
    bad.write_text('{"norm_stats": {"state": {"mean": [1.0], "std": [1.0], "q05": [0.0]}}}')
    with pytest.raises(ValueError, match=r"norm_stats\['state'\] has unknown fields \['q05'\]"):
        ns.load_norm_stats(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match=r"bad.json: not valid JSON"):
        ns.load_norm_stats(bad)
