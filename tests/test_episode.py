"""Episode validation: every kind of bad input names the episode, the step and the key."""

from __future__ import annotations

import numpy as np
import pytest

from psr_jax.data.episode import Episode, EpisodeError, EpisodeSpec
from psr_jax.data.synthetic import synthetic_episode


def _raw(num_steps: int = 8) -> dict:
    return synthetic_episode("plug_insertion", 3, num_steps).to_dict()


def test_round_trip_through_dict():
    ep = synthetic_episode("plug_insertion", 3, 8)
    back = Episode.from_dict(ep.to_dict(), name="x")
    assert back.num_steps == 8 and back.task == "plug_insertion" and back.seed == 3 and back.success is False
    np.testing.assert_array_equal(back.joint_state, ep.joint_state)
    np.testing.assert_array_equal(back.images["right_wrist_0_rgb"], ep.images["right_wrist_0_rgb"])
    assert back.language_instruction == "do the plug insertion"


def test_per_step_instruction_and_bytes_accepted():
    d = _raw()
    d["steps"]["language_instruction"] = np.array([b"push it"] * 8, dtype=object)
    d["episode_metadata"]["task"] = b"plug_insertion"
    ep = Episode.from_dict(d, name="x")
    assert ep.language_instruction == "push it" and ep.task == "plug_insertion"


def test_missing_key_names_it():
    d = _raw()
    del d["steps"]["observation"]["joint_effort"]
    with pytest.raises(EpisodeError, match=r"episode 'ep7', key 'steps/observation/joint_effort': missing key") as e:
        Episode.from_dict(d, name="ep7")
    assert e.value.key == "steps/observation/joint_effort" and e.value.episode == "ep7"


def test_missing_camera_names_it():
    d = _raw()
    del d["steps"]["observation"]["left_wrist_0_rgb"]
    with pytest.raises(EpisodeError, match="steps/observation/left_wrist_0_rgb"):
        Episode.from_dict(d, name="e")


def test_wrong_channel_count():
    d = _raw()
    d["steps"]["observation"]["ft"] = np.zeros((8, 6), np.float32)
    with pytest.raises(EpisodeError, match=r"key 'steps/observation/ft': expected 12 channels, got 6"):
        Episode.from_dict(d, name="e")
    d = _raw()
    d["steps"]["observation"]["base_0_rgb"] = np.zeros((8, 16, 16, 4), np.uint8)
    with pytest.raises(EpisodeError, match=r"base_0_rgb.*expected shape uint8\[8, 16, 16, 3\].*got \[8, 16, 16, 4\]"):
        Episode.from_dict(d, name="e")


def test_wrong_dtype_and_length():
    d = _raw()
    d["steps"]["observation"]["base_0_rgb"] = d["steps"]["observation"]["base_0_rgb"].astype(np.float32)
    with pytest.raises(EpisodeError, match="expected dtype uint8, got float32"):
        Episode.from_dict(d, name="e")
    d = _raw()
    d["steps"]["action"] = d["steps"]["action"][:7]
    with pytest.raises(EpisodeError, match=r"key 'steps/action': expected shape float32\[8, C\], got \[7, 7\]"):
        Episode.from_dict(d, name="e")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_names_step_and_channel(bad):
    d = _raw()
    d["steps"]["observation"]["joint_effort"][5, 2] = bad
    with pytest.raises(EpisodeError, match=rf"episode 'e', step 5, key 'steps/observation/joint_effort': non-finite value {bad} in channel 2") as e:
        Episode.from_dict(d, name="e")
    assert e.value.step == 5


def test_flags_checked():
    d = _raw()
    d["steps"]["is_first"][3] = True
    with pytest.raises(EpisodeError, match=r"step 3, key 'steps/is_first'"):
        Episode.from_dict(d, name="e")
    d = _raw()
    d["steps"]["is_last"][-1] = False
    with pytest.raises(EpisodeError, match=r"step 7, key 'steps/is_last'"):
        Episode.from_dict(d, name="e")


def test_spec_and_min_steps():
    ep = synthetic_episode("t", 0, 8)
    with pytest.raises(EpisodeError, match=r"key 'steps/observation/joint_state': expected 9 channels, got 7"):
        ep.validate(EpisodeSpec(joint_dim=9))
    with pytest.raises(EpisodeError, match="8 steps, fewer than the 9 required"):
        ep.validate(min_steps=9)
    assert EpisodeSpec.of(ep) == EpisodeSpec(ft_channels=12, joint_dim=7, effort_channels=7, action_dim=7, image_size=(16, 16))
