"""Candidate scoring without the checks of ``limbtorch.scoring`` (whose functions check their arguments and call
it): the detector calls it too, on float images it made itself from frames it checked (``Detector._check_inputs``),
where a second range check would be a read-back of the same values.

References:
    Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models, 2004
    (Sec. 4, Eq. 9: the likelihood ratio).
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
from torch import Tensor

from limbtorch._check import check_chunk_points, check_crop_size, check_shape
from limbtorch._sampling import check_sampling_inputs, sample_views
from limbtorch.cameras import CameraRig
from limbtorch.carving import Hull, foreground_views, hidden_views
from limbtorch.crops import with_silhouettes
from limbtorch.eigen import EigenModel, RatioBank

__all__ = ["OCCLUSION_CLEARANCE_M", "ScoringModels", "score_unchecked"]

OCCLUSION_CLEARANCE_M = 0.15  # a point's own limb (radius <= 0.1 m) is not its occluder: the hull nearer is ignored


class ScoringModels(Protocol):
    """What scoring reads of fitted limb models (``models.LimbModels`` has it): ``ratio``, the L (limb,
    background) eigen pairs stacked, ``extents`` (L, 2) each limb's crop (height_m, width_m), the pairs
    themselves (``appearance``, ``background``: the marginals over views with missing data), and ``view_ratio``, the
    single-view pairs stacked (``appearance="views"``; None when not fitted)."""

    ratio: RatioBank
    extents: Tensor
    appearance: tuple[EigenModel, ...]
    background: tuple[EigenModel, ...]
    view_ratio: RatioBank | None


def score_unchecked(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, valid: Tensor | None,
                    crop_size_px: tuple[int, int], chunk_points: int, masks: Tensor | None = None,
                    occluders: Hull | None = None, appearance: str = "composite", silhouettes: Tensor | None = None,
                    in_image: bool = False) -> tuple[Tensor, Tensor]:
    """``scoring.score_points`` without the checks of its tensors (the crop size and chunk are checked, on the host):
    scores (B, L, N) and crop vectors (V, B, L, N, D / V)."""
    crop_size_px = check_crop_size(crop_size_px, "crop_size_px")
    check_chunk_points(chunk_points)
    check_shape(points, "B L N 3", "points")
    b, n_limbs, n, _ = points.shape
    points = points.to(rig.dtype)
    flat = points.reshape(b, n_limbs * n, 3)
    check_sampling_inputs(images, rig, flat)  # crop_views' checks but the extents' (the models': checked when made)
    extents = models.extents.repeat_interleave(n, 0)  # (L*N, 2)
    channels = images.shape[2] + (silhouettes is not None)
    _check_fitted_size(channels * crop_size_px[0] * crop_size_px[1], rig.num_views, models, appearance,
                       silhouettes is not None)  # before the crops are made
    views, inside = sample_views(with_silhouettes(images, silhouettes), rig, flat, extents.to(rig.dtype),
                                 crop_size_px, chunk_points, images.shape[2])
    views = views.reshape(views.shape[0], b, n_limbs, n, -1)  # (V, B, L, N, D / V)
    inside = inside.reshape(b, -1, n_limbs, n).permute(0, 2, 3, 1)  # (B, L, N, V)
    observed = None  # (B, L, N, V) the views that count; None: every view
    ok = inside.all(-1)
    if masks is not None or occluders is not None or in_image:
        if masks is not None:
            observed = foreground_views(masks, rig, points)  # (B, L, N, V)
            ok = observed.any(-1)
        elif in_image:
            observed, ok = inside, inside.any(-1)
        else:  # every view counts where the point is inside every image
            observed = ok[..., None].expand(-1, -1, -1, rig.num_views)
        if occluders is not None:
            seen = observed & ~hidden_views(occluders, rig, points, clearance_m=OCCLUSION_CLEARANCE_M)
            observed = torch.where(seen.any(-1, keepdim=True), seen, observed)  # hidden everywhere: all the same
    if appearance == "views":
        # the V views as a batch dimension of one single-view block: one matmul for all views
        stacked = views.flatten(0, 1)[None]  # (1, V * B, L, N, D / V)
        bank = models.view_ratio  # type: ignore[union-attr]
        per_view = bank.log_ratio_views(stacked).unflatten(0, views.shape[:2]).movedim(0, -1)  # (B, L, N, V)
        ratio = per_view.sum(-1) if observed is None else torch.where(observed, per_view, 0.0).sum(-1)
    else:
        ratio = models.ratio.log_ratio_views(views)  # (B, L, N)
        if observed is not None:
            ratio = _with_missing_views(ratio, views, observed & ok[..., None] & ~observed.all(-1, keepdim=True),
                                        models)
    ok = ok & torch.isfinite(ratio)
    if valid is not None:
        ok = ok & valid
    return torch.where(ok, ratio, ratio.new_tensor(-math.inf)), views


def _check_fitted_size(per_view: int, n_views: int, models: ScoringModels, appearance: str, with_silhouettes: bool
                     ) -> None:
    """ValueError unless each of the ``n_views`` views' crops has the size the models were fitted on (``per_view``
    values)."""
    bank = models.view_ratio if appearance == "views" else models.ratio
    fitted = bank.weights.shape[1] // (1 if appearance == "views" else n_views)  # type: ignore[union-attr]
    if fitted == per_view:
        return
    if fitted == 2 * per_view and not with_silhouettes:
        raise ValueError("silhouettes: these models were fitted with the crops' silhouette channel "
                         "(DetectorConfig.silhouette_channel); pass silhouettes=, (B, V, H, W) bool")
    if 2 * fitted == per_view and with_silhouettes:
        raise ValueError("silhouettes: these models were fitted without the crops' silhouette channel; pass "
                         "silhouettes=None")
    raise ValueError(f"crop_size_px: each view's crop holds {per_view} values, and the models were fitted on "
                     f"{fitted}; use the crop size (and grey, silhouette_channel) they were fitted with")


def _with_missing_views(ratio: Tensor, views: Tensor, partial: Tensor, models: ScoringModels) -> Tensor:
    """``ratio`` (B, L, N) with the points that some but not all views see (``partial`` (B, L, N, V): the views
    that do, all False elsewhere) scored by the marginal log likelihood ratio over those views. One pass per
    limb over its partial points (a host sync: this path runs only with missing views)."""
    rows = partial.any(-1)  # (B, L, N)
    if not bool(rows.any()):
        return ratio
    ratio = ratio.clone()
    for limb in range(ratio.shape[1]):  # the L limbs' own model pairs
        frame, point = rows[:, limb].nonzero().unbind(1)
        if frame.numel() == 0:
            continue
        x = views[:, frame, limb, point].transpose(0, 1).flatten(1)  # (P, D): the crops of view 1, 2, ...
        seen = partial[frame, limb, point]  # (P, V)
        a, g = models.appearance[limb], models.background[limb]
        ratio[frame, limb, point] = (a.marginal_log_likelihood(x, seen)
                                     - g.marginal_log_likelihood(x, seen)).to(ratio.dtype)
    return ratio
