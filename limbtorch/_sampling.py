"""The crops' sampling without the checks of ``limbtorch.crops`` (whose functions check their arguments and call
it): one affine lattice per crop, bilinear ``grid_sample``, each crop's image channels min-max normalised. Scoring
calls it for the fitted models' extents (``LimbModels`` checks them when made; a check of a tensor's values is a
read-back), after ``check_sampling_inputs``."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from limbtorch._check import check_floating, check_same_device, check_shape
from limbtorch.cameras import CameraRig

__all__ = ["check_sampling_inputs", "sample_views"]

_FLAT_EPS = 1e-6  # a crop whose range is below this is flat: it normalises to zeros
_ACCELERATOR_CHUNK = 1 << 14  # least points per grid_sample call off the CPU (the CPU chunk is cache-sized)


def check_sampling_inputs(images: Tensor, rig: CameraRig, points: Tensor) -> dict[str, int]:
    """The host-side checks (no read-back) of crops of (B, V, C, H, W) float images, (H, W) the rig's largest image,
    at (B, N, 3) points on the images' device: ValueError / TypeError naming the argument. Returns the dims (B, V,
    C, H, W, N)."""
    dims: dict[str, int] = {"V": rig.num_views}
    check_shape(images, "B V C H W", "images", dims)
    check_shape(points, "B N 3", "points", dims)
    check_floating(images, "images")
    check_same_device(images, points, "images", "points")
    if (dims["H"], dims["W"]) != rig.max_image_size:
        raise ValueError(f"images: expected (H, W) = {rig.max_image_size} (the rig's), got {(dims['H'], dims['W'])}")
    return dims


def sample_views(images: Tensor, rig: CameraRig, points: Tensor, extent_m: Tensor, size_px: tuple[int, int],
                 chunk: int, normalised: int, angle: float = 0.0) -> tuple[Tensor, Tensor]:
    """``crops.crop_views``' sampling, unchecked (its callers check, ``check_sampling_inputs`` and the extents):
    crops (V, B, N, C * h * w) and validity (B, V, N) of (B, V, C, H, W) float images at (B, N, 3) points in the
    rig's dtype, (N, 2) or (2,) positive extents (height_m, width_m); ``chunk`` points per grid_sample call. Each
    crop's first ``normalised`` channels (the image's) are min-max normalised together, the others (a silhouette)
    kept as sampled. ``angle``: the lattice turned by this many radians in pixels (``crop_views``)."""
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
