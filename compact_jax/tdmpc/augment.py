"""Random-shift image augmentation (DrQ-v2's ``RandomShiftsAug``, used by TD-MPC for pixels; Hansen et al. 2022,
App. B).

Each image is padded by ``pad`` pixels on every side with edge replication and cropped back to its size at a random
integer offset in [0, 2·pad]², i.e. shifted by up to ±``pad`` pixels; all stacked frames of one observation share
the shift. TD-MPC pads ``img_size // 21`` pixels (4 at 84 px), which is 1 at 28 px (``TrainConfig.aug_pad``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def random_shift(key: jax.Array, obs: jax.Array, pad: int) -> jax.Array:
    """Shift each image of ``obs`` (B, H, W, C), any dtype, by an independent random offset of up to ±``pad`` px."""
    if pad == 0:
        return obs
    batch, height, width, channels = obs.shape
    padded = jnp.pad(obs, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (batch, 2), 0, 2 * pad + 1)

    def crop(image, offset):
        return jax.lax.dynamic_slice(image, (offset[0], offset[1], 0), (height, width, channels))

    return jax.vmap(crop)(padded, offsets)
