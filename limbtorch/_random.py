"""Counter-based random numbers: draws that are a pure function of (key, counter), on any device, so that each
frame's randomness comes from its own key and does not depend on what else is in the batch (a frame proposed alone,
in a batch, resumed or on another worker gets the same draws).

The mixer is SplitMix64 (Steele, Lea & Flood, *Fast splittable pseudorandom number generators*, OOPSLA 2014) on
int64 tensors: multiplication wraps modulo 2^64 and logical right shifts are arithmetic shifts masked.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["frame_keys", "mix", "random_bits", "uniform"]

_GOLDEN = -7046029254386353131  # 0x9E3779B97F4A7C15 as a signed int64
_M1 = -4658895280553007687  # 0xBF58476D1CE4E5B9
_M2 = -7723592293110705685  # 0x94D049BB133111EB
_FINGERPRINT_SAMPLES = 1 << 16  # bytes of a frame read for its key


def _shift_right(x: Tensor, k: int) -> Tensor:
    """Logical right shift of int64 ``x`` by ``k`` bits."""
    return (x >> k) & ((1 << (64 - k)) - 1)


def mix(x: Tensor) -> Tensor:
    """SplitMix64's output function of int64 ``x`` (a bijection of 64-bit words), elementwise."""
    z = x + _GOLDEN
    z = (z ^ _shift_right(z, 30)) * _M1
    z = (z ^ _shift_right(z, 27)) * _M2
    return z ^ _shift_right(z, 31)


def random_bits(keys: Tensor, counters: Tensor) -> Tensor:
    """64 random bits (int64) for each (key, counter) pair of broadcast ``keys`` and ``counters`` (int64)."""
    return mix(mix(keys) + counters * _GOLDEN)


def uniform(keys: Tensor, counters: Tensor) -> Tensor:
    """float64 uniforms in [0, 1) (53 random bits each), one per broadcast (key, counter) pair."""
    return _shift_right(random_bits(keys, counters), 11).to(torch.float64) * 2.0 ** -53


def frame_keys(frames: Tensor, seed: int) -> Tensor:
    """(B,) int64 key of each of (B, ...) frames: ``seed`` mixed with a fingerprint of the frame's pixels (a fixed
    sample of its values, every stride-th), so equal frames get equal keys, frames that differ in the sample get
    different ones, whatever the batch. Float frames in [0, 1] are read as their 8-bit levels."""
    flat = frames.reshape(frames.shape[0], -1)
    stride = max(1, flat.shape[1] // _FINGERPRINT_SAMPLES)
    sample = flat[:, ::stride]
    if sample.is_floating_point():
        sample = (sample * 255).round()
    sample = sample.to(torch.int64)
    weights = mix(torch.arange(sample.shape[1], device=sample.device, dtype=torch.int64))
    fingerprint = (sample * weights).sum(1)  # wraps modulo 2^64
    seed = (int(seed) + (1 << 63)) % (1 << 64) - (1 << 63)  # any int seed, as a signed 64-bit word
    return mix(fingerprint + mix(torch.tensor(seed, dtype=torch.int64, device=sample.device)))
