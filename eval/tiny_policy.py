"""A `sim_tiny` policy directory in seconds, for serving tests and `bench/serve.py`.

The embedded openpi pi0.5 checkpoint (`tests/fixtures/openpi_pi05_tiny_a`: action horizon 10, action
dim 32, 224 px, vocabulary 1024) with the tiny PSR preset fitted to one expert episode of the simulated
suite (its F/T and effort channels, its per-task norm stats, a SentencePiece tokenizer trained on its
prompts), the injections' output projections drawn at random (so the PSR path changes the actions, as
after Stage 2), saved by `psr_train.policy.save_policy`. Like a policy trained on `psr sim generate` data
it predicts delta actions (the arm joints relative to the current state, `delta_action_mask`) and masks
its task's idle-arm inputs (`input_channel_masks`). Untrained: it exists to be served, not to
succeed at the task. It lives in `psr_eval` because it draws its episode from the simulator
(`psr_eval.sim`), which `psr_train` may not import.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

from psr_train.config import EMBEDDED_PI05
from psr_train.prompts import prompt_sentences, train_tokenizer

TASK = "plug_insertion"


def build_tiny_policy(
    directory: str | os.PathLike,
    *,
    history: int = 4,
    flow_steps: int = 2,
    image_size: int = 32,
    seed: int = 0,
    fixture: str | os.PathLike = EMBEDDED_PI05,
) -> tuple[pathlib.Path, Any]:
    """Writes the policy to `directory` (replacing it) and returns (its path, the expert episode whose
    observations a test can send; cameras of `image_size` px)."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # the expert episode renders offscreen unless a backend was chosen
    import jax
    import jax.numpy as jnp
    from psr_eval.sim.generate import dataset_fields, expert_episodes
    from psr_train.policy import save_policy

    from openpi_bridge.checkpoint import load_params
    from openpi_bridge.config import Pi05Config
    from openpi_bridge.norm_stats import compute_norm_stats
    from psr_jax.data.delta_actions import compute_delta_stats, delta_key
    from psr_jax.data.episode import Episode
    from psr_jax.data.normalization import NORM_KEYS, TaskNormalizer
    from psr_jax.data.windowing import WindowConfig
    from psr_jax.psr_vla import PSRVLA, tiny_config_for
    from psr_jax.vla_parity import perturb_injection

    root = pathlib.Path(directory)
    fixture = pathlib.Path(fixture)
    episodes = expert_episodes(TASK, episodes=1, seed=seed, image_size=image_size)
    episode = Episode.from_dict(next(episodes), name="ep0")
    episodes.close()  # closes the simulator and its renderer now
    fields = {"ft": episode.ft, "joint_state": episode.joint_state, "joint_effort": episode.joint_effort,
              "action": episode.action}
    stats = {NORM_KEYS[f]: compute_norm_stats(x, key=f) for f, x in fields.items()}
    data = dataset_fields(TASK)  # what `psr sim generate` records: the delta mask, the channel config
    pi05_config = Pi05Config.from_fixture_meta(json.loads((fixture / "meta.json").read_text()))
    tok_path = train_tokenizer(prompt_sentences([episode], TaskNormalizer({TASK: stats})),
                               root.with_name(root.name + ".tokenizer") / "spm", pi05_config.vocab_size)
    base = tiny_config_for(pi05_config)
    psr = base.psr.replace(history=history, ft_channels=episode.ft.shape[1],
                           effort_channels=episode.joint_effort.shape[1])
    model = PSRVLA(base.replace(psr=psr), remat=False)
    key = jax.random.key(seed, impl="rbg")  # rbg: compiles faster on a CPU than threefry
    params = {**load_params(fixture / "params", model.pi05.abstract_params(), dtype=jnp.float32),
              **jax.jit(model.init_psr)(jax.random.fold_in(key, 1))}
    params = perturb_injection(params, seed=seed + 3, scale=0.5)
    window_config = WindowConfig.from_psr(psr, image_size=pi05_config.image_resolution,
                                          delta_action_mask=data["delta_action_mask"])
    k = window_config.action_horizon
    stats[delta_key(k)] = compute_delta_stats([(episode.action, episode.joint_state)], k, task=TASK)
    saved = save_policy(root, model=model, params=params, task=TASK, norm_stats_dir_or_stats=stats,
                        tokenizer_model_path=tok_path, window_config=window_config, num_steps=flow_steps,
                        rng=jax.random.fold_in(key, 2), overwrite=True, action_space=data["action_space"],
                        input_masks=data["input_channel_masks"][TASK])
    return saved, episode
