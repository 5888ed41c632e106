"""Local evidence of part hypotheses: the detector's likelihood ratios and silhouette coverage."""

from __future__ import annotations

import torch
from torch import Tensor

from limbtorch._check import check_shape
from limbtorch.cameras import CameraRig
from limbtorch.carving import foreground_views
from limbtorch.detector import Detector

__all__ = ["score_limbs", "silhouette_coverage"]


def silhouette_coverage(masks: Tensor, rig: CameraRig, segments: Tensor, *, samples: int = 8) -> Tensor:
    """Share of points along each segment that project onto the foreground, over all views.

    Args:
        masks: (B, V, H, W) bool silhouettes (e.g. ``detector.background.foreground(frames)``).
        rig: the V cameras.
        segments: (B, N, 2, 3) [proximal, distal] endpoints, world frame, metres.
        samples: evenly spaced points per segment (both ends included).

    Returns:
        (B, N) in [0, 1]; a point outside a view's image counts as background in that view (each point looked up
        as the carving does, ``carving.foreground_views``).
    """
    dims: dict[str, int] = {"V": rig.num_views}
    h, w = rig.max_image_size
    check_shape(masks, f"B V {h} {w}", "masks", dims)  # another size would look pixels up in the wrong places
    check_shape(segments, "B N 2 3", "segments", dims)
    if masks.dtype != torch.bool:
        raise TypeError(f"masks: expected dtype torch.bool, got {masks.dtype}")
    t = torch.linspace(0, 1, samples, device=segments.device, dtype=segments.dtype)[:, None]  # (samples, 1)
    pts = segments[..., :1, :] + t * (segments[..., 1:, :] - segments[..., :1, :])  # (B, N, samples, 3)
    return foreground_views(masks, rig, pts).to(segments.dtype).mean((-2, -1))  # (B, N)


def score_limbs(detector: Detector, frames: Tensor, positions: Tensor, masks: Tensor | None = None, *,
                axis: Tensor | None = None) -> Tensor:
    """Every limb's log likelihood ratio at its own 3D positions (``Detector.score_limbs``), with a large negative
    finite value (-1e6) instead of -inf where a position falls outside some view, so that messages stay finite.

    Args:
        detector: a fitted ``limbtorch.Detector``.
        frames: (B, V, 3, H, W) uint8 frames (or float images in [0, 1]).
        positions: (B, L, N, 3) limb centres, world frame, metres, L = len(detector.limbs).
        masks: optional (B, V, H, W) bool silhouettes of the frames (``Detector.score_limbs``: read by detectors
            whose crops hold a silhouette channel; default the detector's background model's).
        axis: (B, L, N, 3) the hypotheses' unit axes, for a detector fitted with ``crop_shift`` (e.g. a particle
            rotation's third column).

    Returns:
        (B, L, N) log ratio, in the dtype of ``positions``.
    """
    ratio = detector.score_limbs(frames, positions, masks, axis=axis)
    return torch.where(torch.isfinite(ratio), ratio, ratio.new_tensor(-1e6)).to(positions.dtype)
