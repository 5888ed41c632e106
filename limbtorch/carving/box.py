"""Ray-box intersection (the slab test), the first step of the ray sampler.

References:
    Kay, Kajiya. Ray tracing complex scenes, SIGGRAPH 1986 (the slab test).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch._check import check_shape

__all__ = ["ray_box_intersect"]


def ray_box_intersect(origins: Tensor, dirs: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Intersect half-lines ``origin + t * dir`` (t >= 0) with axis-aligned boxes (slab method).

    Zero direction components (and subnormal ones, whose reciprocal overflows) are handled explicitly (no
    0 * inf, no NaN gradients), a ray starting inside its box has ``t_near = 0``, an all-zero direction hits
    (with t_near = t_far = 0) when its origin is inside, a degenerate box (min > max on some axis) is never
    hit, and infinite bounds make slabs and half-spaces (``t_far`` is inf where the ray never leaves).

    Args:
        origins: (*, 3) ray origins, world frame, metres; finite.
        dirs: (*, 3) directions (need not be unit; t is in units of their length); finite.
        boxes: (*, 2, 3) boxes [min_xyz, max_xyz], +-inf allowed, not NaN; all three broadcast together.

    Returns:
        t_near: (*) entry parameter, >= 0 (0 where not hit).
        t_far: (*) exit parameter (0 where not hit).
        hit: (*) bool.
    """
    check_shape(origins, "* 3", "origins")
    check_shape(dirs, "* 3", "dirs")
    check_shape(boxes, "* 2 3", "boxes")
    for name, x in (("origins", origins), ("dirs", dirs), ("boxes", boxes)):
        if not x.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    for name, x in (("origins", origins), ("dirs", dirs)):
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if bool(boxes.isnan().any()):
        raise ValueError("boxes: expected numbers (+-inf bounds make half-spaces), got NaN")
    return _ray_box(origins, dirs, boxes)


def _ray_box(origins: Tensor, dirs: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``ray_box_intersect`` without the checks (rays of NaN directions are not hit)."""
    lo, hi = boxes[..., 0, :], boxes[..., 1, :]
    zero = torch.isinf(1.0 / dirs.detach())  # zero components, and subnormal ones whose reciprocal overflows
    inv = 1.0 / dirs.masked_fill(zero, 1.0)  # finite, and so is its gradient (no 0 * inf from the unused branch)
    t1, t2 = (lo - origins) * inv, (hi - origins) * inv  # (*, 3)
    inf = inv.new_tensor(math.inf)
    edge = torch.where((origins >= lo) & (origins <= hi), -inf, inf)  # a zero component: all or nothing
    t_near = torch.where(zero, edge, torch.minimum(t1, t2)).amax(-1).clamp_min(0.0)
    t_far = torch.where(zero, -edge, torch.maximum(t1, t2)).amin(-1)
    hit = (t_near <= t_far) & (lo <= hi).all(-1)
    t_far = torch.where(zero.all(-1), t_near, t_far)  # an all-zero direction: the segment is its origin
    zeros = torch.zeros_like(t_near)
    return torch.where(hit, t_near, zeros), torch.where(hit, t_far, zeros), hit
