"""Ray tables: the back-projected ray of every pixel of every view, with what the ray sampler derives from the
rig once (lens bounds, the walk's view constants). The caller holds the table (a ``Detector`` owns one)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from limbtorch.cameras import CameraRig, pixel_rays
from limbtorch.carving._walk import _Walk, _walk_constants
from limbtorch.lens import ring_bounds

__all__ = ["RayTable", "ray_table"]


@dataclass(frozen=True)
class RayTable:
    """Back-projected rays of every pixel of every view of one rig (``ray_table``), and the sampler's per-rig
    constants.

    Attributes:
        directions: (V, H, W, 3) unit ray directions, world frame ((H, W) = the rig's ``max_image_size``).
        valid: (V, H, W) bool: inside the camera's own image and the ray reprojects onto its pixel.
        normalized: (V, H, W, 2) the rays in their camera's frame as undistorted normalised coordinates
            (x / z, y / z).
        rings: ``limbtorch.lens.ring_bounds`` of the rig's lenses (the silhouette boxes' pixel margin).
        walk: the ray walk's view order and projection constants.
        rig: the cameras the table was built for (``matches``).
    """

    directions: Tensor
    valid: Tensor
    normalized: Tensor
    rings: tuple[Tensor, Tensor, Tensor, Tensor] = field(repr=False)
    walk: _Walk = field(repr=False)
    rig: CameraRig = field(repr=False)

    def matches(self, rig: CameraRig) -> bool:
        """Whether the table was built for these cameras (the same rig, or one of equal K, dist, R, t and sizes
        on the same device in the same dtype)."""
        return _same_cameras(self.rig, rig)


def _same_cameras(own: CameraRig, rig: CameraRig) -> bool:
    """Whether two rigs are the same cameras: the same object, or equal K, dist, R, t and sizes on the same device in
    the same dtype (a per-rig table built for ``own`` serves ``rig``)."""
    if own is rig:
        return True
    if (own.device, own.dtype, own.sizes, own.dist.shape) != (rig.device, rig.dtype, rig.sizes, rig.dist.shape):
        return False
    return all(torch.equal(getattr(own, f), getattr(rig, f)) for f in ("K", "dist", "R", "t"))


def ray_table(rig: CameraRig) -> RayTable:
    """Rays of all pixel centres of all views (``cameras.pixel_rays``); pass it to ``sample_candidates``."""
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    directions, valid = pixel_rays(rig)  # (V, H, W, 3), (V, H, W)
    cam = torch.einsum("vab,vhwb->vhwa", rig.R, directions)  # (V, H, W, 3)
    _, r_lim = rig.distortion_bounds
    return RayTable(directions, valid, cam[..., :2] / cam[..., 2:], ring_bounds(rig.dist, rig.valid_radius, r_lim),
                    _walk_constants(rig), rig)
