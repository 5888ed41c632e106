"""Multi-view crops around 3D points: one batched sampling call for all frames, views and points.

Each crop covers a fixed metric extent (height_m x width_m) around the point's projection, at the point's
depth, resampled to h x w, so the appearance model does not depend on the distance to the camera. Each view's
crop is min-max normalised to [0, 1] on its own and the V crops are concatenated (Bhatia et al. 2004, Sec. 3).
With ``silhouettes``, each view's crop also holds the crop of that view's silhouette (0 background, 1 foreground,
bilinear, not normalised) as one more channel after the image's: the shape around the limb, which does not depend
on clothing or lighting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import (
    check_chunk_points,
    check_crop_size,
    check_floating,
    check_same_device,
    check_shape,
    check_tensor,
)
from limbtorch._sampling import check_sampling_inputs, sample_views
from limbtorch.cameras import CameraRig

__all__ = ["Crops", "crop_vectors", "crop_views", "extract_crops", "to_float_images", "with_silhouettes"]

_GREY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma, as cv2.cvtColor(RGB2GRAY)


@dataclass(frozen=True)
class Crops:
    """Normalised multi-view crops.

    values: (B, N, V, C, h, w) each view's crop min-max normalised to [0, 1] (with silhouettes, the last channel is
        the silhouette's crop, as sampled).
    valid: (B, N, V) bool, the point projects inside that view (in front of it and within its image).
    """

    values: Tensor
    valid: Tensor

    def vectors(self) -> Tensor:
        """(B, N, D) concatenated crops, D = V * C * h * w."""
        return self.values.flatten(2)


def to_float_images(frames: Tensor, *, grey: bool = True) -> Tensor:
    """uint8 or float frames (*, C, H, W), C in {1, 3} -> float32 images in [0, 1], (*, 1, H, W) grey (from RGB)
    or (*, C, H, W)."""
    check_tensor(frames, "frames")
    if frames.dim() < 3 or frames.shape[-3] not in (1, 3):
        raise ValueError(f"frames: expected (*, C, H, W) with C = 1 or 3 channels, got {tuple(frames.shape)}")
    if frames.dtype == torch.uint8:
        if grey and frames.shape[-3] == 3:  # luma straight from the bytes: one pass, no float RGB copy
            r, g, b = frames.unbind(-3)
            w = [frames.new_tensor(c / 255.0, dtype=torch.float32) for c in _GREY_WEIGHTS]
            return torch.addcmul(torch.addcmul(r * w[0], g, w[1]), b, w[2])[..., None, :, :]
        return frames.float() / 255.0
    check_floating(frames, "frames")
    frames = frames.to(torch.float32)
    if grey and frames.shape[-3] == 3:
        w = frames.new_tensor(_GREY_WEIGHTS)
        return torch.einsum("...chw,c->...hw", frames, w)[..., None, :, :]
    return frames


def extract_crops(images: Tensor, rig: CameraRig, points: Tensor, extent_m: tuple[float, float] | Tensor,
                  size_px: tuple[int, int], *, silhouettes: Tensor | None = None) -> Crops:
    """Sample an h x w crop of every view around the projection of every point.

    Args:
        images: (B, V, C, H, W) float images in [0, 1] (padded to ``rig.max_image_size``).
        rig: the V cameras, same device; its dtype is used for the projection.
        points: (B, N, 3) world frame, metres.
        extent_m: (height_m, width_m) of the crop at the point's depth, or an (N, 2) tensor of one extent per
            point (so the crops of several limbs come from one call).
        size_px: (h, w) samples per crop.
        silhouettes: optional (B, V, H, W) bool: each crop gets the silhouette's crop as a last channel.

    Returns:
        ``Crops`` with values (B, N, V, C, h, w) (C + 1 channels with silhouettes) and valid (B, N, V).

    References:
        Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models.
        CVPR Workshops 2004, Sec. 3 (multi-view composite images).
    """
    extent, (h, w) = _check(images, rig, points, extent_m, size_px)
    stacked = with_silhouettes(images, silhouettes)
    b, v, c = stacked.shape[:3]
    values, valid = sample_views(stacked, rig, points.to(rig.dtype), extent, (h, w), max(1, points.shape[1]),
                                 images.shape[2])
    return Crops(values.permute(1, 2, 0, 3).reshape(b, points.shape[1], v, c, h, w), valid.permute(0, 2, 1))


def crop_vectors(images: Tensor, rig: CameraRig, points: Tensor, extent_m: tuple[float, float] | Tensor,
                 size_px: tuple[int, int], *, chunk_points: int = 1024, silhouettes: Tensor | None = None
                 ) -> tuple[Tensor, Tensor]:
    """Multi-view vectors of many points (``extract_crops(...).vectors()``), sampled in chunks of points.

    Args:
        images: (B, V, C, H, W) float images in [0, 1].
        rig: the V cameras.
        points: (B, N, 3) world frame, metres.
        extent_m: (height_m, width_m) crop extent, or (N, 2) one per point.
        size_px: (h, w) samples per crop.
        chunk_points: points per sampling call on the CPU (its sample grid is B * chunk * V * h * w * 2 floats:
            2 MB for one frame of 4 views and 8x8 crops at 1,024, which sampled the detector's 14,336 points in
            23 ms against 28 ms at 256 on this project's 2-core machine); accelerators take at least 16,384.
        silhouettes: optional (B, V, H, W) bool: each view's crop also holds its silhouette's (``extract_crops``).

    Returns:
        vectors: (B, N, D) with D = V * C * h * w (V * (C + 1) * h * w with silhouettes); all_valid: (B, N) bool,
        inside every view.
    """
    views, valid = crop_views(images, rig, points, extent_m, size_px, chunk_points=chunk_points,
                              silhouettes=silhouettes)
    return views.permute(1, 2, 0, 3).flatten(2), valid


def crop_views(images: Tensor, rig: CameraRig, points: Tensor, extent_m: tuple[float, float] | Tensor,
               size_px: tuple[int, int], *, chunk_points: int = 1024, silhouettes: Tensor | None = None,
               each_view: bool = False, angle_deg: float = 0.0) -> tuple[Tensor, Tensor]:
    """``crop_vectors`` stored view by view, the layout the eigen scorer reads without a transpose.

    ``angle_deg`` turns every crop's sampling lattice about its centre in the image, in pixels (x right, y down:
    positive turns clockwise as displayed), e.g. to show a model its training limbs at other in-plane angles.

    Returns:
        views: (V, B, N, C * h * w) ((C + 1) * h * w with silhouettes): ``views[:, b, n].flatten()`` is the vector
        of point n; all_valid: (B, N) bool, inside every view; with ``each_view`` instead (B, V, N), whether the
        crop's centre lies in front of view v and inside its own image (``CameraRig.project``).
    """
    extent, size = _check(images, rig, points, extent_m, size_px)
    check_chunk_points(chunk_points)
    if not isinstance(each_view, bool):
        raise TypeError(f"each_view: expected a bool, got {type(each_view).__name__}")
    if isinstance(angle_deg, bool) or not isinstance(angle_deg, (int, float)) or not math.isfinite(angle_deg):
        raise ValueError(f"angle_deg: expected a finite number of degrees, got {angle_deg!r}")
    views, valid = sample_views(with_silhouettes(images, silhouettes), rig, points.to(rig.dtype), extent, size,
                                chunk_points, images.shape[2], math.radians(angle_deg))
    return views, valid if each_view else valid.all(1)


def with_silhouettes(images: Tensor, silhouettes: Tensor | None) -> Tensor:
    """Images (B, V, C, H, W) with the silhouettes (B, V, H, W) bool as one more channel (1.0 foreground), or the
    images themselves without silhouettes."""
    if silhouettes is None:
        return images
    check_tensor(silhouettes, "silhouettes")
    b, v, _, h, w = images.shape
    check_shape(silhouettes, f"{b} {v} {h} {w}", "silhouettes")
    if silhouettes.dtype != torch.bool:
        raise TypeError(f"silhouettes: expected dtype torch.bool, got {silhouettes.dtype}")
    check_same_device(images, silhouettes, "images", "silhouettes")
    return torch.cat([images, silhouettes[:, :, None].to(images.dtype)], 2)


def _check(images: Tensor, rig: CameraRig, points: Tensor, extent_m: tuple[float, float] | Tensor,
           size_px: tuple[int, int]) -> tuple[Tensor, tuple[int, int]]:
    """Validate the crop arguments; the extent as a (2,) or (N, 2) tensor in the rig's dtype, and (h, w)."""
    dims = check_sampling_inputs(images, rig, points)
    if isinstance(extent_m, Tensor):
        check_shape(extent_m, "N 2", "extent_m", dims)
        extent = extent_m.to(device=points.device, dtype=rig.dtype)
    else:
        if isinstance(extent_m, (str, bytes)) or len(extent_m) != 2:
            raise ValueError(f"extent_m: expected (height_m, width_m), got {extent_m!r}")
        extent = points.new_tensor([float(e) for e in extent_m], dtype=rig.dtype)
    size = check_crop_size(size_px, "size_px")
    if not bool(((extent > 0) & (extent < math.inf)).all()):
        raise ValueError(f"extent_m: expected positive finite (height_m, width_m), got {extent_m}")
    return extent, size
