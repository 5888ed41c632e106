"""Self-occlusion: which views see a 3D point past the person's own body (the paper's suggested improvement for
the lower arms). A view is *hidden* for a point when the person's visual hull lies on the straight line from the
point to that camera's centre, beyond a clearance that leaves out the point's own limb."""

from __future__ import annotations

import torch
from torch import Tensor

from limbtorch._check import check_positive, check_tensor
from limbtorch.cameras import CameraRig
from limbtorch.carving.hull import Hull

__all__ = ["hidden_views"]


def hidden_views(hull: Hull, rig: CameraRig, points: Tensor, *, clearance_m: float, reach_m: float = 1.0) -> Tensor:
    """Per view, whether each point is hidden behind the hull: some sample of the segment from the point towards
    the camera centre, from ``clearance_m`` to ``reach_m`` away at half-voxel steps, lies in an occupied voxel.

    Args:
        hull: (B, X, Y, Z) the person's visual hull (``visual_hull``).
        rig: the V cameras.
        points: (B, *, 3) world frame, metres (frame b's points against frame b's hull).
        clearance_m: the part of the line nearer the point than this is left out (the point's own limb: its
            radius and more).
        reach_m: how far towards the camera to look (the body's extent; the hull ends before the camera).

    Returns:
        (B, *, V) bool, True where the view's line of sight meets the hull.
    """
    check_tensor(points, "points")
    if points.dim() < 2 or points.shape[0] != hull.occupied.shape[0] or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape ({hull.occupied.shape[0]}, ..., 3), got {tuple(points.shape)}")
    check_positive(clearance_m, "clearance_m", "a positive length in metres")
    check_positive(reach_m, "reach_m", "a positive length in metres")
    lead = points.shape[1:-1]
    flat = points.reshape(points.shape[0], -1, 3)  # (B, N, 3)
    b, n = flat.shape[:2]
    step = hull.voxel_m / 2
    count = max(1, int((reach_m - clearance_m) / step) + 1)
    hidden = []
    for centre in rig.centers.to(flat):  # (3,) one camera at a time: (B, N, S) samples
        towards = centre - flat  # (B, N, 3)
        unit = towards / towards.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        dist = clearance_m + step * torch.arange(count, device=flat.device, dtype=flat.dtype)  # (S,)
        samples = flat[:, :, None] + unit[:, :, None] * dist[:, None]  # (B, N, S, 3)
        near = dist[None, None] < towards.norm(dim=-1, keepdim=True)  # before the camera only
        inside = hull.contains(samples.reshape(b, -1, 3)).reshape(b, n, count) & near
        hidden.append(inside.any(-1))
    return torch.stack(hidden, -1).reshape(b, *lead, len(hidden))
