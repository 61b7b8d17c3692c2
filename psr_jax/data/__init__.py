"""psr_jax/data: demonstrations to training batches (issue 5, items 2-4 and 6).

    episode.py        `Episode`: one RLDS episode (the recorder's hand-over format) and its validation
    rlds.py           `write_dataset` / `RLDSDataset` / `read_dataset`: tfds RLDS, array_record, atomic,
                      per-task train/held-out split, per-task norm stats (openpi norm_stats.json)
    normalization.py  `TaskNormalizer`: per-task q01/q99 applied to histories, targets and actions alike
    images.py         openpi's resize_with_pad in numpy, uint8 -> [-1, 1]
    windowing.py      `WindowConfig`, `prepare_episode`, `sensor_window`, `make_window` (schema.py layout)
    loader.py         `WindowLoader`: seeded per-epoch shuffle, host/mesh sharding, prefetch, exact resume
    synthetic.py      index-encoding synthetic episodes (tests, benchmarks)
    stats_cli.py      `psr data stats DIR`
    schema.py         the window-key schema (the coordinator's)
"""
