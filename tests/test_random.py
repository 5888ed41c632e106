"""limbtorch._random: counter-based draws (SplitMix64 against a Python reference) and per-frame keys."""

from __future__ import annotations

import torch

from limbtorch._random import frame_keys, mix, random_bits, uniform

_MASK = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    """SplitMix64's output function on unsigned 64-bit Python ints (Steele et al. 2014)."""
    z = (x + 0x9E3779B97F4A7C15) & _MASK
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def _signed(x: int) -> int:
    return x - (1 << 64) if x >= 1 << 63 else x


def test_mix_is_splitmix64():
    xs = [0, 1, 2, 12345, -1, -(1 << 63), (1 << 63) - 1, 0x0123456789ABCDEF]
    assert mix(torch.tensor(xs)).tolist() == [_signed(_splitmix64(x & _MASK)) for x in xs]
    assert _splitmix64(0) == 0xE220A8397B1DCDAF  # the published first output from state 0


def test_uniform_and_bits_are_functions_of_key_and_counter():
    keys, counters = torch.tensor([3, 3, 4]), torch.tensor([7, 7, 7])
    bits = random_bits(keys, counters)
    assert bits[0] == bits[1] and bits[0] != bits[2]
    u = uniform(torch.tensor(11), torch.arange(200_000))
    assert u.dtype == torch.float64 and 0 <= float(u.min()) and float(u.max()) < 1
    assert abs(float(u.mean()) - 0.5) < 0.005 and abs(float(u.var()) - 1 / 12) < 0.002
    assert torch.equal(uniform(torch.tensor(11), torch.arange(5, 10)), u[5:10])  # no state: any slice


def test_frame_keys_follow_the_pixels_not_the_batch():
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (3, 2, 3, 40, 50), generator=g, dtype=torch.uint8)
    keys = frame_keys(frames, seed=5)
    assert torch.equal(frame_keys(frames[[2, 0]], seed=5), keys[[2, 0]]) and len(set(keys.tolist())) == 3
    assert not torch.equal(frame_keys(frames, seed=6), keys)
    assert torch.equal(frame_keys(frames.float() / 255, seed=5), keys)  # float frames in [0, 1] as their levels
