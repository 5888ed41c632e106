"""Candidate scoring for all limbs at once: crops around 3D points, then each limb's log likelihood ratio; and
the refinement below the search step.

``score_points`` is the tracker's local evidence as much as the detector's: any (B, L, N, 3) limb centres, each
limb's crops scored by its own (limb, background) eigen pair in one matmul per view (``eigen.RatioBank``).

References:
    Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models, 2004
    (Sec. 4, Eq. 9: the likelihood ratio; Sec. 6: finer search around the best candidates).
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
from torch import Tensor

from limbtorch._check import check_shape, check_tensor
from limbtorch.cameras import CameraRig
from limbtorch.crops import crop_views
from limbtorch.eigen import RatioBank

__all__ = ["ScoringModels", "refine_points", "score_points", "select_top"]


class ScoringModels(Protocol):
    """What scoring reads of fitted limb models (``models.LimbModels`` has it): ``ratio``, the L (limb,
    background) eigen pairs stacked, and ``extents`` (L, 2) each limb's crop (height_m, width_m)."""

    ratio: RatioBank
    extents: Tensor


def score_points(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, valid: Tensor | None = None,
                 *, crop_size_px: tuple[int, int], chunk_points: int = 256, return_views: bool = False
                 ) -> Tensor | tuple[Tensor, Tensor]:
    """Every limb's log likelihood ratio at its own 3D points.

    Args:
        images: (B, V, C, H, W) float images in [0, 1] (``crops.to_float_images``), (H, W) = the rig's.
        rig: the V cameras.
        models: L limbs' ratio bank and crop extents (``LimbModels``).
        points: (B, L, N, 3) limb centres, world frame, metres.
        valid: optional (B, L, N) bool; points not valid score -inf.
        crop_size_px: (h, w) samples of each view's crop (the models' D = V * C * h * w).
        chunk_points: points per crop-sampling call on the CPU.
        return_views: also return the crop vectors.

    Returns:
        (B, L, N) log ratio, -inf where not valid or outside some view; with ``return_views`` also the crops
        (V, B, L, N, C * h * w), view by view.
    """
    n_limbs = models.extents.shape[0]
    check_tensor(points, "points")
    dims = check_shape(points, f"{images.shape[0]} {n_limbs} N 3", "points")
    if valid is not None:
        check_shape(valid, f"{images.shape[0]} {n_limbs} {dims['N']}", "valid")
    scores, views = _score(images, rig, models, points.to(rig.dtype), valid, crop_size_px, chunk_points)
    return (scores, views) if return_views else scores


def _score(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, valid: Tensor | None,
           crop_size_px: tuple[int, int], chunk_points: int) -> tuple[Tensor, Tensor]:
    """``score_points`` without the checks: scores (B, L, N) and crop vectors (V, B, L, N, D / V)."""
    b, n_limbs, n, _ = points.shape
    extents = models.extents.repeat_interleave(n, 0)  # (L*N, 2)
    views, inside = crop_views(images, rig, points.reshape(b, n_limbs * n, 3), extents, crop_size_px,
                               chunk_points=chunk_points)
    views = views.reshape(views.shape[0], b, n_limbs, n, -1)  # (V, B, L, N, D / V)
    ratio = models.ratio.log_ratio_views(views)  # (B, L, N)
    ok = inside.reshape(b, n_limbs, n) & torch.isfinite(ratio)
    if valid is not None:
        ok = ok & valid
    return torch.where(ok, ratio, ratio.new_tensor(-math.inf)), views


def select_top(points: Tensor, scores: Tensor, views: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """The ``k`` best of each frame and limb, sorted by score.

    Args:
        points: (B, L, N, 3); scores: (B, L, N); views: (V, B, L, N, D / V) their crop vectors.

    Returns:
        points (B, L, K, 3), scores (B, L, K), views (V, B, L, K, D / V), K = min(k, N).
    """
    top, idx = scores.topk(min(k, scores.shape[-1]), dim=-1)  # (B, L, K)
    return _take(points, idx), top, _take_views(views, idx)


def refine_points(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, scores: Tensor,
                  views: Tensor, *, step_m: float, count: int, crop_size_px: tuple[int, int],
                  chunk_points: int = 256) -> tuple[Tensor, Tensor, Tensor]:
    """Best of a 3x3x3 grid of offsets (``step_m`` / 3 apart) around each of the first ``count`` points.

    Args:
        images, rig, models: as in ``score_points``.
        points: (B, L, K, 3) sorted by score; scores: (B, L, K); views: (V, B, L, K, D / V) their crops.
        step_m: the search step, metres (the grid spans it).
        count: how many of the best points to refine (at most K).

    Returns:
        points (B, L, K, 3), scores (B, L, K) and views (V, B, L, K, D / V), sorted by score; a point whose score
        is -inf stays as it is.
    """
    b, n_limbs, _, _ = points.shape
    r = min(count, points.shape[2])
    s = torch.tensor([-1.0, 0.0, 1.0], device=points.device, dtype=points.dtype) * step_m / 3
    offsets = torch.stack(torch.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)  # (27, 3)
    grid = (points[:, :, :r, None] + offsets).reshape(b, n_limbs, -1, 3)  # (B, L, R*27, 3)
    alive = torch.isfinite(scores[:, :, :r])[..., None].expand(-1, -1, -1, offsets.shape[0])  # (B, L, R, 27)
    grid_scores, grid_views = _score(images, rig, models, grid, alive.reshape(b, n_limbs, -1), crop_size_px,
                                     chunk_points)
    best, arg = grid_scores.reshape(b, n_limbs, r, -1).max(-1)  # (B, L, R)
    pick = arg + torch.arange(r, device=arg.device) * offsets.shape[0]  # (B, L, R) into the R*27 grid points
    best = torch.where(torch.isfinite(scores[:, :, :r]), best, scores[:, :, :r])
    points = torch.cat([_take(grid, pick), points[:, :, r:]], 2)
    views = torch.cat([_take_views(grid_views, pick), views[:, :, :, r:]], 3)
    scores = torch.cat([best, scores[:, :, r:]], 2)
    order = scores.argsort(dim=-1, descending=True)  # (B, L, K)
    return _take(points, order), torch.gather(scores, 2, order), _take_views(views, order)


def _take(points: Tensor, idx: Tensor) -> Tensor:
    """points (B, L, N, 3) at idx (B, L, K) -> (B, L, K, 3)."""
    return torch.gather(points, 2, idx[..., None].expand(-1, -1, -1, points.shape[-1]))


def _take_views(views: Tensor, idx: Tensor) -> Tensor:
    """Crop vectors (V, B, L, N, D / V) at idx (B, L, K) -> (V, B, L, K, D / V)."""
    return torch.gather(views, 3, idx[None, ..., None].expand(views.shape[0], -1, -1, -1, views.shape[-1]))
