"""Validation helpers for the public boundary: shapes, dtypes and devices with messages that state the contract."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["as_generator", "as_index", "check_chunk_points", "check_count", "check_crop_size", "check_floating",
           "check_non_negative", "check_positive", "check_same_device", "check_shape", "check_tensor",
           "check_unit_range"]


def check_tensor(x: object, name: str) -> Tensor:
    """Raise TypeError unless ``x`` is a tensor; return it."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    return x


def check_shape(x: object, spec: str, name: str, dims: dict[str, int] | None = None) -> dict[str, int]:
    """Check ``x`` against a shape spec such as ``"* N 3"`` or ``"B V H W"``.

    Letters bind across calls sharing ``dims``; digits are fixed sizes; ``*`` (first only) matches any leading
    dims; ``_`` matches any single size. Raises ValueError naming the argument, expected and actual shape.

    Returns:
        ``dims``, updated with the sizes bound here.
    """
    x = check_tensor(x, name)
    dims = {} if dims is None else dims
    tokens = spec.split()
    lead = bool(tokens) and tokens[0] == "*"  # "" is a 0-d tensor
    fixed = tokens[1:] if lead else tokens
    shape = tuple(x.shape)
    ok = len(shape) >= len(fixed) if lead else len(shape) == len(fixed)
    tail = shape[len(shape) - len(fixed) :] if ok else ()
    bound: dict[str, int] = {}
    if ok:
        for tok, size in zip(fixed, tail, strict=True):
            if tok == "_":
                continue
            if tok.isdigit():
                ok = ok and size == int(tok)
                continue
            want = dims.get(tok, bound.get(tok))
            if want is not None and want != size:
                ok = False
            bound[tok] = size
    if not ok:
        parts = ["*"] if lead else []
        for tok in fixed:
            known = dims.get(tok)
            parts.append(f"{tok}={known}" if known is not None else tok)
        raise ValueError(f"{name}: expected shape ({', '.join(parts)}), got {shape}")
    dims.update(bound)
    return dims


def check_floating(x: Tensor, name: str) -> None:
    """Raise TypeError unless ``x`` has a floating dtype."""
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")


def check_same_device(x: Tensor, ref: Tensor, name: str, ref_name: str) -> None:
    """Raise ValueError unless ``x`` and ``ref`` are on the same device."""
    if x.device != ref.device:
        raise ValueError(f"{name}: expected device {ref.device} (that of {ref_name}), got {x.device}")


def as_index(x: Tensor, name: str) -> Tensor:
    """Return integer index tensor ``x`` as int64, raising TypeError for other dtypes."""
    if x.dtype.is_floating_point or x.dtype == torch.bool or x.is_complex():
        raise TypeError(f"{name}: expected an integer tensor, got dtype {x.dtype}")
    return x.long()


def check_crop_size(size_px: object, name: str) -> tuple[int, int]:
    """A crop's (h, w) samples: two ints of at least 2 each; ValueError naming ``name`` otherwise."""
    if isinstance(size_px, (str, bytes)) or not hasattr(size_px, "__len__") or len(size_px) != 2 or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in size_px):
        raise ValueError(f"{name}: expected (h, w) ints, got {size_px!r}")
    h, w = size_px
    if h < 2 or w < 2:
        raise ValueError(f"{name}: expected (h, w) of at least 2 samples each, got {size_px}")
    return h, w


def check_chunk_points(chunk_points: object) -> None:
    """Raise ValueError unless ``chunk_points`` (points per crop-sampling call) is a positive int."""
    if not isinstance(chunk_points, int) or isinstance(chunk_points, bool) or chunk_points < 1:
        raise ValueError(f"chunk_points: expected a positive int, got {chunk_points!r}")


def check_unit_range(x: Tensor, name: str) -> None:
    """Raise ValueError unless float frames hold values in [0, 1] (NaN is outside); uint8 frames pass."""
    if x.is_floating_point() and x.numel():
        low, high = torch.aminmax(x)
        if not bool((low >= 0) & (high <= 1)):  # one read-back
            raise ValueError(f"{name}: expected float values in [0, 1] (or uint8 frames), got values from "
                             f"{float(low)} to {float(high)} (scale 0-255 floats by 1/255)")


def check_count(value: object, name: str, minimum: int = 1) -> None:
    """Raise ValueError unless ``value`` is a Python int (not a bool) of at least ``minimum``."""
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        want = "a positive int" if minimum == 1 else f"an int >= {minimum}"
        raise ValueError(f"{name}: expected {want}, got {value!r}")


def _is_real(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_positive(value: object, name: str, expected: str = "a positive finite number") -> None:
    """Raise ValueError unless ``value`` is a finite int or float above 0 (bools and NaN are not)."""
    if not _is_real(value) or value <= 0:
        raise ValueError(f"{name}: expected {expected}, got {value!r}")


def check_non_negative(value: object, name: str, expected: str = "a non-negative finite number") -> None:
    """Raise ValueError unless ``value`` is a finite int or float of at least 0 (bools and NaN are not)."""
    if not _is_real(value) or value < 0:
        raise ValueError(f"{name}: expected {expected}, got {value!r}")


def as_generator(generator: object, device: torch.device | str | None = None) -> torch.Generator:
    """A ``torch.Generator`` as given, or one on ``device`` seeded with an int; TypeError naming ``generator``
    for anything else (a bool included)."""
    if isinstance(generator, torch.Generator):
        return generator
    if isinstance(generator, int) and not isinstance(generator, bool):
        return torch.Generator(device=device if device is not None else "cpu").manual_seed(generator)
    raise TypeError(f"generator: expected a torch.Generator or an int seed, got {type(generator).__name__}")
