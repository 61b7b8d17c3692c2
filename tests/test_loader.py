"""The window loader: deterministic order, host sharding, mesh placement, exact resume mid-epoch."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from psr_jax.data.episode import EpisodeError
from psr_jax.data.loader import LoaderConfig, WindowLoader
from psr_jax.data.rlds import RLDSDataset, write_dataset
from psr_jax.data.synthetic import synthetic_episode
from psr_jax.data.windowing import get_window_config, make_window

CFG = get_window_config("tiny")  # h = 3, k = 4, p = 4, A = 10, 24 px


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("loader") / "ds"
    eps = [synthetic_episode(task, 10 * ti + i, 10 + i) for ti, task in enumerate(("plug_insertion", "board_wiping")) for i in range(4)]
    write_dataset(out, eps, name="synthetic", heldout_fraction=0.0)
    return RLDSDataset(out)


def _loader(ds, **kw):
    lc = dict(batch_size=8, seed=3, prefetch=2, num_workers=2)
    lc.update({k: kw.pop(k) for k in list(kw) if k in LoaderConfig.__dataclass_fields__})
    return WindowLoader(ds, CFG, LoaderConfig(**lc), process_index=kw.pop("process_index", 0),
                        process_count=kw.pop("process_count", 1), **kw)


def _equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b)))


def test_windows_and_batches(dataset):
    with _loader(dataset) as loader:
        # 2 tasks x (10 + 11 + 12 + 13) steps, one window per step; batches of 8, the remainder dropped.
        assert loader.num_windows == 92 and loader.batches_per_epoch == 11
        batch = next(loader)
        assert batch["ft_history"].shape == (8, 3, 12) and batch["actions"].shape == (8, 4, 10)
        assert batch["images"]["left_wrist_0_rgb"].shape == (8, 24, 24, 3) and batch["image_masks"]["base_0_rgb"].all()
        # Each row is exactly the window `windowing` cuts at that (episode, t).
        rows = loader.batch_indices(0, 0)
        for r, row in enumerate(rows[:3]):
            e, t = loader.index[row]
            ep = dataset.episode("train", int(e))
            want = make_window(ep, int(t), loader.normalizer, CFG)
            assert _equal({k: batch[k][r] for k in want if k not in ("images", "image_masks")},
                          {k: v for k, v in want.items() if k not in ("images", "image_masks")})
            np.testing.assert_array_equal(batch["images"]["base_0_rgb"][r], want["images"]["base_0_rgb"])


def test_displacement_stats_for_the_loaders_horizon_come_from_the_training_split(dataset):
    """The dataset stores no stats for p = 4 (too short for its default p = 30): the loader computes them
    from the TRAIN split, whichever split it reads."""
    assert "displacement_p4" not in dataset.norm_stats("plug_insertion")
    with _loader(dataset, prefetch=0) as loader:
        got = loader.normalizer.displacement_stats("plug_insertion", 4)
    train = [dataset.episode("train", i) for i, e in enumerate(dataset.entries("train")) if e["task"] == "plug_insertion"]
    d = np.concatenate([e.joint_state[4:].astype(np.float64) - e.joint_state[:-4] for e in train])
    np.testing.assert_allclose(got.q01, np.quantile(d, 0.01, axis=0), atol=1e-12)
    np.testing.assert_allclose(got.q99, np.quantile(d, 0.99, axis=0), atol=1e-12)


def test_epochs_are_seeded_permutations(dataset):
    with _loader(dataset, with_images=False) as loader:
        seen = [loader.batch_indices(0, b) for b in range(loader.batches_per_epoch)]
        flat = np.concatenate(seen)
        assert len(np.unique(flat)) == 88  # 11 batches x 8 distinct windows, no repeats within an epoch
        np.testing.assert_array_equal(loader.epoch_order(0), np.random.default_rng((3, 0)).permutation(92))
        assert not np.array_equal(loader.epoch_order(0), loader.epoch_order(1))
    with _loader(dataset, with_images=False, seed=4) as other:
        assert not np.array_equal(other.epoch_order(0), np.random.default_rng((3, 0)).permutation(92))
    with _loader(dataset, with_images=False, shuffle=False) as ordered:
        np.testing.assert_array_equal(ordered.batch_indices(0, 1), np.arange(8, 16))


def test_resume_mid_epoch_gives_identical_batches(dataset):
    # Stop after 7 batches of the 11-batch epoch 0, then compare the next 9 (crossing into epoch 1).
    with _loader(dataset) as run:
        for _ in range(7):
            next(run)
        state = json.loads(json.dumps(run.state()))  # what a checkpoint stores
        assert state["epoch"] == 0 and state["batch"] == 7
        reference = [next(run) for _ in range(9)]
        assert run.state()["epoch"] == 1 and run.state()["batch"] == 5
    with _loader(dataset) as resumed:
        resumed.restore(state)
        again = [next(resumed) for _ in range(9)]
    assert all(_equal(a, b) for a, b in zip(reference, again, strict=True))
    # The prefetch thread changes nothing: building on the caller's thread gives the same batches.
    with _loader(dataset, prefetch=0) as inline:
        inline.restore(state)
        assert _equal(next(inline), reference[0])


def test_restore_rejects_foreign_state(dataset):
    with _loader(dataset, with_images=False) as loader:
        state = loader.state()
        with pytest.raises(ValueError, match="seed is 9 in the state, 3 here"):
            loader.restore({**state, "seed": 9})
        with pytest.raises(ValueError, match="batch 11 outside"):
            loader.restore({**state, "batch": 11})


def test_hosts_take_disjoint_rows_of_the_global_batch(dataset):
    with _loader(dataset, with_images=False) as single:
        whole = [next(single) for _ in range(2)]
    parts = []
    for i in range(2):
        with _loader(dataset, with_images=False, process_index=i, process_count=2) as host:
            assert host.local_batch_size == 4
            parts.append([next(host) for _ in range(2)])
    for b in range(2):
        joined = jax.tree.map(lambda x, y: np.concatenate([x, y]), parts[0][b], parts[1][b])
        assert _equal(joined, whole[b])
    with pytest.raises(ValueError, match="not divisible by the process count 3"):
        _loader(dataset, process_count=3)


def test_a_position_saved_by_two_hosts_resumes_on_one(dataset):
    """The state is the global position: two hosts' rows of the batches after it, joined, are the batches
    one host resumed from that state builds (and a state that still names a process count loads)."""
    parts, states = [], []
    for i in range(2):
        with _loader(dataset, with_images=False, process_index=i, process_count=2) as host:
            for _ in range(3):
                next(host)
            states.append(json.loads(json.dumps(host.state())))
            parts.append([next(host) for _ in range(2)])
    assert states[0] == states[1] and "process_count" not in states[0]
    with _loader(dataset, with_images=False) as single:
        single.restore({**states[0], "process_count": 2})
        assert (single.state()["epoch"], single.state()["batch"]) == (0, 3)
        for b in range(2):
            joined = jax.tree.map(lambda x, y: np.concatenate([x, y]), parts[0][b], parts[1][b])
            assert _equal(joined, next(single))


def test_num_epochs_and_errors_propagate(dataset, tmp_path):
    with _loader(dataset, with_images=False, num_epochs=1) as loader:
        assert sum(1 for _ in loader) == 11
    short = [synthetic_episode("plug_insertion", 0, 12), synthetic_episode("plug_insertion", 7, 4)]
    write_dataset(tmp_path / "short", short, name="x", heldout_fraction=0.0)
    with pytest.raises(EpisodeError, match=r"episode 'train\[1\] \(plug_insertion, seed 7\)', key 'steps': episode has 4 steps"):
        _loader(RLDSDataset(tmp_path / "short"))


def test_mesh_placement(dataset):
    mesh = jax.make_mesh((len(jax.devices()), 1), ("batch", "fsdp"), axis_types=(jax.sharding.AxisType.Auto,) * 2)
    with _loader(dataset, with_images=False, mesh=mesh) as loader, _loader(dataset, with_images=False) as plain:
        a, b = next(loader), next(plain)
    assert isinstance(a["actions"], jax.Array) and a["actions"].sharding.spec == jax.sharding.PartitionSpec(("batch", "fsdp"))
    assert _equal(a, b)


def test_mesh_placement_on_8_devices(dataset):
    # A fresh interpreter (~3 s): the device count is fixed when jax initialises its backend.
    code = textwrap.dedent(f"""
        import jax, numpy as np
        jax.config.update("jax_num_cpu_devices", 8)
        from psr_jax.data.loader import LoaderConfig, WindowLoader
        from psr_jax.data.rlds import RLDSDataset
        from psr_jax.data.windowing import get_window_config
        mesh = jax.make_mesh((4, 2), ("batch", "fsdp"), axis_types=(jax.sharding.AxisType.Auto,) * 2)
        ds = RLDSDataset({str(dataset.path)!r})
        with WindowLoader(ds, get_window_config("tiny"), LoaderConfig(batch_size=8, seed=3), mesh=mesh) as l:
            b = next(l)
        x = b["actions"]
        assert x.shape == (8, 4, 10) and len(x.addressable_shards) == 8, x.sharding
        assert {{s.data.shape for s in x.addressable_shards}} == {{(1, 4, 10)}}
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-3000:]


def test_prompt_tokenized_with_the_unpadded_state(dataset, tmp_path):
    import sentencepiece

    from openpi_bridge.tokenizer import PaligemmaTokenizer

    words = "do the plug insertion board wiping Task State Action".split()
    sentences = [f"Task: do the {words[i % 5]} {words[(i + 2) % 5]}, State: {i % 256} {(7 * i) % 256};\nAction: " for i in range(300)]
    prefix = tmp_path / "spm"
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(sentences), model_prefix=str(prefix), vocab_size=400, model_type="bpe", byte_fallback=True,
        character_coverage=1.0, normalization_rule_name="identity", remove_extra_whitespaces=False,
        pad_id=0, eos_id=1, bos_id=2, unk_id=3, minloglevel=2)
    tok = PaligemmaTokenizer(prefix.with_suffix(".model"), max_len=64)
    with _loader(dataset, with_images=False, tokenizer=tok.tokenize) as loader:
        batch = next(loader)
        e, t = loader.index[loader.batch_indices(0, 0)[0]]
        state = batch["state"][0]
    assert batch["tokenized_prompt"].shape == (8, 64) and batch["tokenized_prompt"].dtype == np.int32
    # openpi tokenizes the normalized state before padding it to the action dimension: 7 joints, not 10.
    want, mask = tok.tokenize(dataset.episode("train", int(e)).language_instruction, state[:7])
    np.testing.assert_array_equal(batch["tokenized_prompt"][0], want)
    np.testing.assert_array_equal(batch["tokenized_prompt_mask"][0], mask)


def test_error_in_the_prefetch_thread_reaches_the_consumer(dataset):
    def tokenizer(prompt, state):
        raise ValueError(f"prompt too long: {prompt!r}")

    with _loader(dataset, with_images=False, tokenizer=tokenizer) as loader:
        with pytest.raises(ValueError, match="prompt too long: 'do the "):
            next(loader)
        assert loader.state()["batch"] == 0  # nothing was consumed


def test_mismatched_norm_stats_file_names_episode_and_key(tmp_path):
    from openpi_bridge.norm_stats import load_norm_stats, save_norm_stats

    write_dataset(tmp_path / "ds", [synthetic_episode("board_wiping", s, 12) for s in range(3)], name="x", heldout_fraction=0.0)
    stats_dir = tmp_path / "ds" / "norm_stats" / "board_wiping"
    stats = load_norm_stats(stats_dir)
    stats["joint_effort"] = type(stats["ft"])(**{f: getattr(stats["joint_effort"], f)[:5] for f in ("mean", "std", "q01", "q99")})
    save_norm_stats(stats_dir, stats)  # e.g. stats of another robot copied over
    with pytest.raises(EpisodeError, match=r"episode 'train\[0\] \(board_wiping, seed 0\)', key 'norm_stats/board_wiping/joint_effort': "
                                           r"mismatched norm stats: 5 channels, the episode's joint_effort has 7"):
        _loader(RLDSDataset(tmp_path / "ds"))
