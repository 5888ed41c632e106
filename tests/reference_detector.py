"""Naive reference of the detector's scoring: one candidate, one view at a time, in Python loops."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["crop_one", "score_candidates_loop"]


def crop_one(image: Tensor, rig, view: int, point: Tensor, extent_m: tuple[float, float],
             size_px: tuple[int, int]) -> tuple[Tensor, bool]:
    """One view's crop (C, h, w) of one point, min-max normalised, and whether the point is inside that view."""
    pixels, depth, valid = rig.project(point[None].to(rig.dtype))  # (V, 1, 2), (V, 1), (V, 1)
    u, v = (float(c) for c in pixels[view, 0])
    z = float(depth[view, 0])
    h, w = size_px
    height, width = image.shape[-2:]
    fx, fy = float(rig.K[view, 0, 0]), float(rig.K[view, 1, 1])
    grid = torch.empty(1, h, w, 2, dtype=image.dtype)
    for i in range(h):
        for j in range(w):
            du = ((j + 0.5) / w - 0.5) * extent_m[1] * fx / max(z, 1e-6)
            dv = ((i + 0.5) / h - 0.5) * extent_m[0] * fy / max(z, 1e-6)
            grid[0, i, j, 0] = (u + du + 0.5) / width * 2 - 1
            grid[0, i, j, 1] = (v + dv + 0.5) / height * 2 - 1
    crop = F.grid_sample(image[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    lo, hi = float(crop.min()), float(crop.max())
    crop = (crop - lo) / (hi - lo) if hi - lo > 1e-6 else torch.zeros_like(crop)
    return crop, bool(valid[view, 0])


def score_candidates_loop(det, images: Tensor, points: Tensor, valid: Tensor) -> Tensor:
    """(B, L, N) log ratios of candidates, each cropped and scored alone (-inf where not valid).

    Args:
        det: a fitted ``Detector``.
        images: (B, V, C, H, W) float images.
        points: (B, L, N, 3) candidates; valid: (B, L, N).
    """
    b, n_limbs, n, _ = points.shape
    out = torch.full((b, n_limbs, n), -math.inf, dtype=torch.float32)
    for bi in range(b):
        for li in range(n_limbs):
            extent = tuple(float(e) for e in det.models.extents[li])
            limb_model, bg_model = det.models.appearance[li], det.models.background[li]
            for ni in range(n):
                if not bool(valid[bi, li, ni]):
                    continue
                crops, inside = [], True
                for vi in range(det.rig.num_views):
                    crop, ok = crop_one(images[bi, vi], det.rig, vi, points[bi, li, ni], extent,
                                        det.config.crop_size_px)
                    crops.append(crop.flatten())
                    inside = inside and ok
                if inside:
                    x = torch.cat(crops)
                    out[bi, li, ni] = float(limb_model.log_likelihood(x) - bg_model.log_likelihood(x))
    return out
