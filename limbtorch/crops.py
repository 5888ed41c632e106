"""Multi-view crops around 3D points: one batched sampling call for all frames, views and points.

Each crop covers a fixed metric extent (height_m x width_m) around the point's projection, at the point's
depth, resampled to h x w, so the appearance model does not depend on the distance to the camera. Each view's
crop is min-max normalised to [0, 1] on its own and the V crops are concatenated (Bhatia et al. 2004, Sec. 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from limbtorch._check import check_floating, check_same_device, check_shape
from limbtorch.cameras import CameraRig

__all__ = ["Crops", "extract_crops", "to_float_images", "crop_vectors"]

_GREY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma, as cv2.cvtColor(RGB2GRAY)
_FLAT_EPS = 1e-6  # a crop whose range is below this is flat: it normalises to zeros


@dataclass(frozen=True)
class Crops:
    """Normalised multi-view crops.

    values: (B, N, V, C, h, w) each view's crop min-max normalised to [0, 1].
    valid: (B, N, V) bool, the point projects inside that view (in front of it and within its image).
    """

    values: Tensor
    valid: Tensor

    def vectors(self) -> Tensor:
        """(B, N, D) concatenated crops, D = V * C * h * w."""
        return self.values.flatten(2)


def to_float_images(frames: Tensor, *, grey: bool = True) -> Tensor:
    """uint8 or float frames (*, 3, H, W) -> float32 images in [0, 1], (*, 1, H, W) grey or (*, 3, H, W)."""
    images = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames
    check_floating(images, "frames")
    if grey and images.shape[-3] == 3:
        w = images.new_tensor(_GREY_WEIGHTS)
        images = torch.einsum("...chw,c->...hw", images, w)[..., None, :, :]
    return images


def extract_crops(images: Tensor, rig: CameraRig, points: Tensor, extent_m: tuple[float, float] | Tensor,
                  size_px: tuple[int, int]) -> Crops:
    """Sample an h x w crop of every view around the projection of every point.

    Args:
        images: (B, V, C, H, W) float images in [0, 1] (padded to ``rig.max_image_size``).
        rig: the V cameras, same device; its dtype is used for the projection.
        points: (B, N, 3) world frame, metres.
        extent_m: (height_m, width_m) of the crop at the point's depth, or an (N, 2) tensor of one extent per
            point (so the crops of several limbs come from one call).
        size_px: (h, w) samples per crop.

    Returns:
        ``Crops`` with values (B, N, V, C, h, w) and valid (B, N, V).

    References:
        Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models.
        CVPR Workshops 2004, Sec. 3 (multi-view composite images).
    """
    dims: dict[str, int] = {"V": rig.num_views}
    check_shape(images, "B V C H W", "images", dims)
    check_shape(points, "B N 3", "points", dims)
    check_floating(images, "images")
    check_same_device(images, points, "images", "points")
    if (dims["H"], dims["W"]) != rig.max_image_size:
        raise ValueError(f"images: expected (H, W) = {rig.max_image_size} (the rig's), got {(dims['H'], dims['W'])}")
    if isinstance(extent_m, Tensor):
        check_shape(extent_m, "N 2", "extent_m", dims)
        extent = extent_m.to(device=points.device, dtype=rig.dtype)
    else:
        extent = points.new_tensor([float(e) for e in extent_m], dtype=rig.dtype)
    h, w = (int(s) for s in size_px)
    if not (extent > 0).all():
        raise ValueError(f"extent_m: expected positive (height_m, width_m), got {extent_m}")
    if h < 2 or w < 2:
        raise ValueError(f"size_px: expected (h, w) of at least 2 samples each, got {size_px}")
    return _sample(images, rig, points.to(rig.dtype), extent, (h, w))


def _sample(images: Tensor, rig: CameraRig, points: Tensor, extent_m: Tensor, size_px: tuple[int, int]) -> Crops:
    b, v, c, H, W = images.shape
    n = points.shape[1]
    h, w = size_px
    pixels, depth, valid = rig.project(points)  # (B, V, N, 2), (B, V, N), (B, V, N) in the rig's dtype
    focal = torch.stack([rig.K[:, 0, 0], rig.K[:, 1, 1]], -1)  # (V, 2) fx, fy
    half = extent_m.flip(-1) / 2  # (2,) or (N, 2) half width, half height, metres
    size = pixels.new_tensor([W, H])
    # Centre and half-size of each crop in grid_sample's normalised coordinates (align_corners=False), then
    # the per-sample grid in the images' dtype: the large (B, V, N, h, w, 2) tensor is built once, cheaply.
    centre = ((pixels + 0.5) / size * 2 - 1).to(images.dtype)  # (B, V, N, 2)
    radius = (half * focal[:, None, :] / depth.clamp_min(1e-6)[..., None] / size * 2).to(images.dtype)
    steps_u = torch.linspace(-1.0, 1.0, w, dtype=images.dtype, device=images.device) * (w - 1) / w
    steps_v = torch.linspace(-1.0, 1.0, h, dtype=images.dtype, device=images.device) * (h - 1) / h
    offset = torch.stack(torch.broadcast_tensors(steps_u[None, :], steps_v[:, None]), -1)  # (h, w, 2)
    grid = torch.addcmul(centre[..., None, None, :], radius[..., None, None, :], offset)  # (B, V, N, h, w, 2)
    sampled = F.grid_sample(images.reshape(b * v, c, H, W), grid.reshape(b * v, n * h, w, 2),
                            mode="bilinear", padding_mode="border", align_corners=False)  # (B*V, C, N*h, w)
    crops = sampled.reshape(b, v, c, n, h, w).permute(0, 3, 1, 2, 4, 5)  # (B, N, V, C, h, w)
    lo = crops.amin(dim=(-3, -2, -1), keepdim=True)  # (B, N, V, 1, 1, 1)
    span = crops.amax(dim=(-3, -2, -1), keepdim=True) - lo
    scale = torch.where(span > _FLAT_EPS, span.clamp_min(_FLAT_EPS).reciprocal(), torch.zeros_like(span))
    return Crops((crops - lo) * scale, valid.permute(0, 2, 1))  # a flat crop normalises to zeros


def crop_vectors(images: Tensor, rig: CameraRig, points: Tensor, extent_m: tuple[float, float] | Tensor,
                 size_px: tuple[int, int], *, chunk_points: int = 4096) -> tuple[Tensor, Tensor]:
    """Multi-view vectors of many points, in chunks of ``chunk_points`` to bound memory.

    Args:
        images: (B, V, C, H, W) float images in [0, 1].
        rig: the V cameras.
        points: (B, N, 3) world frame, metres.
        extent_m: (height_m, width_m) crop extent, or (N, 2) one per point.
        size_px: (h, w) samples per crop.
        chunk_points: points per sampling call (memory: B * chunk * V * C * h * w floats).

    Returns:
        vectors: (B, N, D) with D = V * C * h * w; all_valid: (B, N) bool, inside every view.
    """
    vectors, valid = [], []
    for start in range(0, points.shape[1], chunk_points):
        stop = start + chunk_points
        extent = extent_m[start:stop] if isinstance(extent_m, Tensor) else extent_m
        crops = extract_crops(images, rig, points[:, start:stop], extent, size_px)
        vectors.append(crops.vectors())
        valid.append(crops.valid.all(-1))
    if not vectors:
        d = rig.num_views * images.shape[2] * size_px[0] * size_px[1]
        return images.new_zeros(points.shape[0], 0, d), torch.zeros(points.shape[0], 0, dtype=torch.bool,
                                                                     device=points.device)
    return torch.cat(vectors, 1), torch.cat(valid, 1)
