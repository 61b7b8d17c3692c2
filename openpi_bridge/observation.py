"""pi0.5's model input: the `Observation` struct, its validation, and openpi's eval-time preprocessing.

Fields (batch B; `Pi05Config` fixes the rest):
    images/<camera>          float32[B, h, w, 3] in [-1, 1] (uint8 [0, 255] is converted by `from_dict`)
    image_masks/<camera>     bool[B]             False: the camera is absent for that example
    state                    float32[B, action_dim]   (pi0.5 reads it only through the tokenized prompt)
    tokenized_prompt         int32[B, max_token_len]
    tokenized_prompt_mask    bool[B, max_token_len]   True on real tokens

`validate_observation` checks all of this before anything is compiled and names the offending field;
`preprocess_observation` is openpi's `preprocess_observation(train=False)`: cameras taken in the
configured order, resized with padding to the model resolution when needed, missing masks filled True,
and with `train=True` openpi's image augmentation (`augment_image`, via the augmax library).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from openpi_bridge.config import Pi05Config


@struct.dataclass
class Observation:
    """openpi's `Observation` for pi0.5 (the pi0-FAST-only fields are omitted)."""

    images: dict[str, Float[Array, "B h w 3"]]
    image_masks: dict[str, Bool[Array, " B"]]
    state: Float[Array, "B s"]
    tokenized_prompt: Int[Array, "B l"] | None = None
    tokenized_prompt_mask: Bool[Array, "B l"] | None = None

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Observation:
        """From openpi's dict layout (`image`, `image_mask`, `state`, `tokenized_prompt`, ...)."""
        if ("tokenized_prompt" in data) != ("tokenized_prompt_mask" in data):
            raise ValueError("tokenized_prompt and tokenized_prompt_mask must be provided together")
        for key in ("image", "state"):
            if key not in data:
                raise ValueError(f"observation dict lacks {key!r}; has {sorted(data)}")
        images = {}
        for name, image in data["image"].items():
            if image.dtype == np.uint8:
                image = jnp.asarray(image, jnp.float32) / 255.0 * 2.0 - 1.0
            images[name] = image
        return cls(
            images=images,
            image_masks=dict(data.get("image_mask", {})),
            state=data["state"],
            tokenized_prompt=data.get("tokenized_prompt"),
            tokenized_prompt_mask=data.get("tokenized_prompt_mask"),
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"image": dict(self.images), "image_mask": dict(self.image_masks), "state": self.state}
        if self.tokenized_prompt is not None:
            out["tokenized_prompt"] = self.tokenized_prompt
            out["tokenized_prompt_mask"] = self.tokenized_prompt_mask
        return out

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])


def _describe(x: Any) -> str:
    return f"shape {tuple(x.shape)} dtype {jnp.dtype(x.dtype).name}"


def _expect(field: str, x: Any, shape: tuple[int, ...], kind: str) -> None:
    """Raise naming `field` unless x has `shape` and a dtype of `kind` ('float', 'int' or 'bool')."""
    if x is None:
        raise ValueError(f"observation.{field}: missing; expected shape {shape} ({kind})")
    dtype = jnp.dtype(x.dtype)
    ok = {
        "float": jnp.issubdtype(dtype, jnp.floating),
        "int": jnp.issubdtype(dtype, jnp.integer),
        "bool": dtype == jnp.bool_,
    }[kind]
    if tuple(x.shape) != tuple(shape) or not ok:
        raise ValueError(f"observation.{field}: expected shape {tuple(shape)} ({kind}), got {_describe(x)}")


def validate_observation(obs: Observation, config: Pi05Config) -> None:
    """Check every field's presence, shape and dtype against `config`; raise one clear error if not.

    Images may have any height/width (they are resized with padding); the batch size is taken from
    `state`. Works on arrays and on `jax.ShapeDtypeStruct`s alike (shapes only, no values).
    """
    if not isinstance(obs, Observation):
        raise TypeError(f"expected an openpi_bridge Observation, got {type(obs).__name__}")
    if obs.state is None or len(obs.state.shape) != 2:
        raise ValueError(f"observation.state: expected shape (B, {config.action_dim}), got {_describe(obs.state)}")
    b = obs.state.shape[0]
    _expect("state", obs.state, (b, config.action_dim), "float")
    missing = [k for k in config.image_keys if k not in obs.images]
    if missing:
        raise ValueError(f"observation.images: missing cameras {missing}; expected {list(config.image_keys)}, got {list(obs.images)}")
    for key in config.image_keys:
        image = obs.images[key]
        if len(image.shape) != 4 or image.shape[0] != b or image.shape[3] != 3:
            raise ValueError(f"observation.images[{key!r}]: expected shape ({b}, h, w, 3), got {_describe(image)}")
        if not jnp.issubdtype(jnp.dtype(image.dtype), jnp.floating):
            raise ValueError(
                f"observation.images[{key!r}]: expected a float image in [-1, 1], got {_describe(image)} "
                "(uint8 images are converted by Observation.from_dict)"
            )
        if key in obs.image_masks:
            _expect(f"image_masks[{key!r}]", obs.image_masks[key], (b,), "bool")
    if (obs.tokenized_prompt is None) != (obs.tokenized_prompt_mask is None):
        raise ValueError("observation.tokenized_prompt and tokenized_prompt_mask must be given together")
    if obs.tokenized_prompt is not None:
        _expect("tokenized_prompt", obs.tokenized_prompt, (b, config.max_token_len), "int")
        _expect("tokenized_prompt_mask", obs.tokenized_prompt_mask, (b, config.max_token_len), "bool")


def resize_with_pad(images: Float[Array, "B h w 3"], height: int, width: int) -> Float[Array, "B {height} {width} 3"]:
    """Resize keeping the aspect ratio (bilinear), then pad with -1 (black) to (height, width), as openpi does."""
    cur_h, cur_w = images.shape[1:3]
    ratio = max(cur_w / width, cur_h / height)
    new_h, new_w = int(cur_h / ratio), int(cur_w / ratio)
    resized = jax.image.resize(images, (images.shape[0], new_h, new_w, images.shape[3]), method="linear")
    resized = jnp.clip(resized, -1.0, 1.0)
    pad_h0, rem_h = divmod(height - new_h, 2)
    pad_w0, rem_w = divmod(width - new_w, 2)
    pad = ((0, 0), (pad_h0, pad_h0 + rem_h), (pad_w0, pad_w0 + rem_w), (0, 0))
    return jnp.pad(resized, pad, constant_values=-1.0)


def geometric_transforms(height: int, width: int, geometry: float = 1.0) -> list:
    """The crop/resize/rotation of openpi's augmentation for a non-wrist camera (augmax transforms), with
    the crop margin and rotation range scaled by `geometry` (`Pi05Config.augment_geometry`); none at 0."""
    import augmax  # imported here: only training with augmentation needs it

    if geometry <= 0:
        return []
    crop = 1.0 - (1.0 - 0.95) * geometry  # exactly 0.95 at geometry 1 (openpi)
    return [
        augmax.RandomCrop(int(width * crop), int(height * crop)),
        augmax.Resize(width, height),
        augmax.Rotate((-5 * geometry, 5 * geometry)),
    ]


def augment_image(
    rng: jax.Array, key: str, image: Float[Array, "B h w 3"], geometry: float = 1.0
) -> Float[Array, "B h w 3"]:
    """openpi's training augmentation (augmax): for cameras whose name has no "wrist", a 95% random crop
    resized back and a rotation in ±5° (`geometric_transforms`, scaled by `geometry`); colour jitter
    (brightness 0.3, contrast 0.4, saturation 0.5) for all. Every example gets `jax.random.split(rng, B)[i]`;
    openpi passes the same `rng` for each camera."""
    import augmax  # imported here: only training with augmentation needs it

    height, width = image.shape[1:3]
    transforms = [] if "wrist" in key else geometric_transforms(height, width, geometry)
    transforms.append(augmax.ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5))
    unit = image / 2.0 + 0.5  # augmax works on [0, 1]
    out = jax.vmap(augmax.Chain(*transforms))(jax.random.split(rng, image.shape[0]), unit)
    return out * 2.0 - 1.0


def preprocess_observation(
    obs: Observation, config: Pi05Config, *, rng: jax.Array | None = None, train: bool = False
) -> Observation:
    """openpi's `preprocess_observation`: the configured cameras in order, at the model resolution,
    each with a mask (True where none was given); with `train=True` also `augment_image` (needs `rng`)."""
    validate_observation(obs, config)
    if train and rng is None:
        raise ValueError("preprocess_observation(train=True) needs an rng for the image augmentation")
    b = obs.state.shape[0]
    images, masks = {}, {}
    for key in config.image_keys:
        image = obs.images[key]
        if tuple(image.shape[1:3]) != config.image_resolution:
            image = resize_with_pad(image, *config.image_resolution)
        if train:
            image = augment_image(rng, key, image, config.augment_geometry)
        images[key] = image
        masks[key] = jnp.asarray(obs.image_masks[key]) if key in obs.image_masks else jnp.ones((b,), jnp.bool_)
    return Observation(
        images=images,
        image_masks=masks,
        state=obs.state,
        tokenized_prompt=obs.tokenized_prompt,
        tokenized_prompt_mask=obs.tokenized_prompt_mask,
    )
