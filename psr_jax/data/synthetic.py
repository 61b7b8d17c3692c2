"""Synthetic episodes whose values encode their own indices, for tests and benchmarks of the pipeline.

Every value is a closed-form function of (seed, step, channel), so a window's contents can be checked
by hand-computed indices:

    ft[t, c]            = seed + 0.01 t + 0.1 c     (strictly increasing in t: each frame is identifiable)
    joint_state[t, j]   = seed + 0.02 t - 0.3 j
    joint_effort[t, j]  = seed - 0.03 t + 0.2 j
    action[t, a]        = seed + 0.04 t + 0.5 a
    <camera i>[t]       = uint8 (t + 40 i + x + y) mod 256 at pixel (y, x)
"""

from __future__ import annotations

import numpy as np

from psr_jax.data.episode import Episode, EpisodeSpec
from psr_jax.data.schema import CAMERAS


def synthetic_episode(
    task: str,
    seed: int,
    num_steps: int,
    *,
    image_size: int = 16,
    joint_dim: int = 7,
    action_dim: int | None = None,
    ft_channels: int = 12,
    cameras: tuple[str, ...] = CAMERAS,
) -> Episode:
    """A valid episode of `num_steps` steps (see the module docstring for its values)."""
    t = np.arange(num_steps, dtype=np.float64)[:, None]
    a_dim = joint_dim if action_dim is None else action_dim
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    yx = np.add.outer(np.arange(image_size), np.arange(image_size))
    images = {
        cam: np.broadcast_to(((np.arange(num_steps)[:, None, None] + 40 * i + yx[None]) % 256).astype(np.uint8)[..., None],
                             (num_steps, image_size, image_size, 3)).copy()
        for i, cam in enumerate(cameras)
    }
    steps = np.arange(num_steps)
    return Episode(
        images=images,
        ft=f32(seed + 0.01 * t + 0.1 * np.arange(ft_channels)),
        joint_state=f32(seed + 0.02 * t - 0.3 * np.arange(joint_dim)),
        joint_effort=f32(seed - 0.03 * t + 0.2 * np.arange(joint_dim)),
        action=f32(seed + 0.04 * t + 0.5 * np.arange(a_dim)),
        reward=f32(steps == num_steps - 1),
        is_first=steps == 0,
        is_last=steps == num_steps - 1,
        is_terminal=steps == num_steps - 1,
        language_instruction=f"do the {task.replace('_', ' ')}",
        task=task,
        seed=seed,
        success=seed % 2 == 0,
        name=f"{task}/seed={seed}",
    ).validate(EpisodeSpec(cameras=cameras, ft_channels=ft_channels))
