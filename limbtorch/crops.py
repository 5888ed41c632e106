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
import torch.nn.functional as F
from torch import Tensor

from limbtorch._check import check_floating, check_same_device, check_shape, check_tensor
from limbtorch.cameras import CameraRig

__all__ = ["Crops", "crop_vectors", "crop_views", "extract_crops", "to_float_images", "with_silhouettes"]

_GREY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601 luma, as cv2.cvtColor(RGB2GRAY)
_FLAT_EPS = 1e-6  # a crop whose range is below this is flat: it normalises to zeros
_ACCELERATOR_CHUNK = 1 << 14  # least points per grid_sample call off the CPU (the CPU chunk is cache-sized)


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
    values, valid = _sample(stacked, rig, points.to(rig.dtype), extent, (h, w), max(1, points.shape[1]),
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
    _check_chunk(chunk_points)
    if not isinstance(each_view, bool):
        raise TypeError(f"each_view: expected a bool, got {type(each_view).__name__}")
    if isinstance(angle_deg, bool) or not isinstance(angle_deg, (int, float)) or not math.isfinite(angle_deg):
        raise ValueError(f"angle_deg: expected a finite number of degrees, got {angle_deg!r}")
    views, valid = _sample(with_silhouettes(images, silhouettes), rig, points.to(rig.dtype), extent, size,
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
        if isinstance(extent_m, (str, bytes)) or len(extent_m) != 2:
            raise ValueError(f"extent_m: expected (height_m, width_m), got {extent_m!r}")
        extent = points.new_tensor([float(e) for e in extent_m], dtype=rig.dtype)
    size = _check_size(size_px, "size_px")
    if not bool(((extent > 0) & (extent < math.inf)).all()):
        raise ValueError(f"extent_m: expected positive finite (height_m, width_m), got {extent_m}")
    return extent, size


def _check_size(size_px: object, name: str) -> tuple[int, int]:
    """A crop's (h, w) samples: two ints of at least 2 each; ValueError naming ``name`` otherwise."""
    if isinstance(size_px, (str, bytes)) or not hasattr(size_px, "__len__") or len(size_px) != 2 or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in size_px):
        raise ValueError(f"{name}: expected (h, w) ints, got {size_px!r}")
    h, w = size_px
    if h < 2 or w < 2:
        raise ValueError(f"{name}: expected (h, w) of at least 2 samples each, got {size_px}")
    return h, w


def _check_chunk(chunk_points: object) -> None:
    if not isinstance(chunk_points, int) or isinstance(chunk_points, bool) or chunk_points < 1:
        raise ValueError(f"chunk_points: expected a positive int, got {chunk_points!r}")


def _sample(images: Tensor, rig: CameraRig, points: Tensor, extent_m: Tensor, size_px: tuple[int, int],
            chunk: int, normalised: int, angle: float = 0.0) -> tuple[Tensor, Tensor]:
    """Crops (V, B, N, C * h * w) and validity (B, V, N); ``chunk`` points per grid_sample call. Each crop's first
    ``normalised`` channels (the image's) are min-max normalised together, the others (a silhouette) kept as
    sampled. ``angle``: the lattice turned by this many radians in pixels (``crop_views``)."""
    b, v, c, H, W = images.shape
    n = points.shape[1]
    h, w = size_px
    if b == 0:
        return (images.new_zeros(v, 0, n, c * h * w), torch.zeros(0, v, n, dtype=torch.bool, device=images.device))
    pixels, depth, valid = rig.project(points)  # (B, V, N, 2), (B, V, N), (B, V, N) in the rig's dtype
    focal = torch.stack([rig.K[:, 0, 0], rig.K[:, 1, 1]], -1)  # (V, 2) fx, fy
    half = extent_m.flip(-1) / 2  # (2,) or (N, 2) half width, half height, metres
    size = pixels.new_tensor([W, H])
    # Centre and half-size of each crop in grid_sample's normalised coordinates (align_corners=False). The
    # sample grid is affine in them: (u, v) of sample j = (cu + ru su_j, cv + rv sv_j), built chunk by chunk
    # (so it stays in cache) as one (n, 4) x (4, h*w*2) product (6 when turned) that writes grid_sample's
    # interleaved layout.
    centre = ((pixels + 0.5) / size * 2 - 1).to(images.dtype)  # (B, V, N, 2)
    radius = (half * focal[:, None, :] / depth.clamp_min(1e-6)[..., None] / size * 2).to(images.dtype)
    steps_u = torch.linspace(-1.0, 1.0, w, dtype=images.dtype, device=images.device) * (w - 1) / w
    steps_v = torch.linspace(-1.0, 1.0, h, dtype=images.dtype, device=images.device) * (h - 1) / h
    su, sv = (s.reshape(-1) for s in torch.broadcast_tensors(steps_u[None, :], steps_v[:, None]))  # (h*w,)
    zero, one = torch.zeros_like(su), torch.ones_like(su)
    if angle == 0.0:
        coeffs = torch.stack([radius[..., 0], centre[..., 0], radius[..., 1], centre[..., 1]], -1)  # (B, V, N, 4)
        rows = [(su, zero), (one, zero), (zero, sv), (zero, one)]  # ru, cu, rv, cv
    else:  # turned in pixels: du = cos ru su - sin rv (H / W) sv, dv = sin ru (W / H) su + cos rv sv
        cos, sin, ru, rv = math.cos(angle), math.sin(angle), radius[..., 0], radius[..., 1]
        coeffs = torch.stack([cos * ru, -sin * rv * (H / W), centre[..., 0], sin * ru * (W / H), cos * rv,
                              centre[..., 1]], -1)  # (B, V, N, 6)
        rows = [(su, zero), (sv, zero), (one, zero), (zero, su), (zero, sv), (zero, one)]
    basis = torch.stack([torch.stack(r, -1) for r in rows]).reshape(len(rows), h * w * 2)
    flat_images = images.reshape(b * v, c, H, W)
    out = images.new_empty(v, b, n, c * h * w)
    chunk = chunk if images.device.type == "cpu" else max(chunk, _ACCELERATOR_CHUNK)  # few large launches there
    for s in range(0, n, chunk):  # cache-sized chunks
        e = min(s + chunk, n)
        grid = (coeffs[:, :, s:e].reshape(-1, len(rows)) @ basis).reshape(b * v, (e - s) * h, w, 2)
        sampled = F.grid_sample(flat_images, grid, mode="bilinear",
                                padding_mode="border", align_corners=False)  # (B*V, C, n*h, w)
        crops = sampled.reshape(b, v, c, e - s, h * w).transpose(2, 3).reshape(b, v, e - s, -1)  # (B, V, n, C*h*w)
        split = normalised * h * w  # the image's channels end here; a silhouette's follow, as sampled
        image = crops[..., :split]
        lo = image.amin(-1, keepdim=True)
        span = image.amax(-1, keepdim=True) - lo
        scale = torch.where(span > _FLAT_EPS, span.clamp_min(_FLAT_EPS).reciprocal(), torch.zeros_like(span))
        if normalised < c:  # the silhouette's channel
            out[:, :, s:e, split:] = crops[..., split:].transpose(0, 1)
        # In place in the sampled temporary (one pass less) unless autograd needs it; a flat crop gives zeros.
        image = (image - lo) * scale if image.requires_grad else image.sub_(lo).mul_(scale)
        out[:, :, s:e, :split] = image.transpose(0, 1)
    return out, valid


