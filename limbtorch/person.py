"""Where the person is, from the silhouettes alone: the coarse visual hull's largest blob, its centre and height.

This is the frame a person-relative search is relative to (issue 14; not yet used by ``Detector``): the same
estimator on training and test frames, so a limb's region can be learned relative to the person and searched
wherever the person stands.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_positive, check_shape
from limbtorch.cameras import CameraRig
from limbtorch.carving import visual_hull

__all__ = ["PersonLocation", "locate_person"]


@dataclass(frozen=True)
class PersonLocation:
    """The person in each of B frames.

    Attributes:
        centre: (B, 3) centroid of the person's hull voxels, world frame, metres (zeros where not found).
        low: (B,) the hull's lowest and high (B,) its highest extent along the up axis, metres (the feet, the head).
        volume_m3: (B,) the hull's volume, cubic metres.
        found: (B,) bool: a blob of at least the minimum volume was found.
    """

    centre: Tensor
    low: Tensor
    high: Tensor
    volume_m3: Tensor
    found: Tensor

    @property
    def height_m(self) -> Tensor:
        """(B,) the hull's extent along the up axis, metres (0 where not found)."""
        return torch.where(self.found, self.high - self.low, self.high.new_zeros(()))


def locate_person(masks: Tensor, rig: CameraRig, volume: Tensor, *, voxel_m: float = 0.1, up_axis: int = 2,
                  radius_m: float = 0.6, min_volume_m3: float = 0.01, min_views: int | None = None
                  ) -> PersonLocation:
    """Locate the person in every frame: the visual hull of the silhouettes over ``volume`` at ``voxel_m``; on the
    floor plane, the column neighbourhood (``radius_m``) holding the most hull voxels is the person (a second
    person, a shadow or a stray blob elsewhere is left out); their voxels give the centre and the height.

    Args:
        masks: (B, V, H, W) bool silhouettes, (H, W) = ``rig.max_image_size``.
        rig: the V cameras.
        volume: (2, 3) [min_xyz, max_xyz] box the person can be in (e.g. the capture area), metres.
        voxel_m: the hull's voxel side, metres.
        up_axis: the world axis that points up (0, 1 or 2: x, y or z; the built-in capture's is z).
        radius_m: horizontal radius around the densest column that belongs to the person.
        min_volume_m3: a smaller blob is no person (``found`` False; its frame gives no centre).
        min_views: passed to ``visual_hull`` (default: every view).

    Returns:
        ``PersonLocation`` of the B frames; empty silhouettes give found False, never an error.
    """
    check_shape(volume, "2 3", "volume")
    check_positive(voxel_m, "voxel_m", "a positive length in metres")
    check_positive(radius_m, "radius_m", "a positive length in metres")
    check_positive(min_volume_m3, "min_volume_m3", "a positive volume in cubic metres")
    if isinstance(up_axis, bool) or up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis: expected 0, 1 or 2 (x, y or z up), got {up_axis!r}")
    hull = visual_hull(masks, rig, volume, voxel_m, min_views=min_views)
    occ = hull.occupied.movedim(up_axis + 1, -1)  # (B, P, Q, U): two floor axes, then up
    columns = occ.sum(-1, dtype=torch.float32)  # (B, P, Q) voxels per floor cell
    reach = max(1, round(radius_m / voxel_m))
    dense = torch.nn.functional.avg_pool2d(columns[:, None], 2 * reach + 1, stride=1, padding=reach,
                                           count_include_pad=True)[:, 0]  # (B, P, Q)
    b, p, q = dense.shape
    seed = dense.flatten(1).argmax(1)  # (B,) the densest neighbourhood's cell
    sp, sq = seed // q, seed % q
    ip = torch.arange(p, device=occ.device)[None, :, None]
    iq = torch.arange(q, device=occ.device)[None, None, :]
    near = (ip - sp[:, None, None]).square() + (iq - sq[:, None, None]).square() <= reach * reach  # (B, P, Q)
    person = occ & near[..., None]  # (B, P, Q, U)
    count = person.flatten(1).sum(1)  # (B,)
    volume_m3 = count.to(hull.origin.dtype) * voxel_m ** 3
    found = volume_m3 >= min_volume_m3
    centres = hull.centres().movedim(up_axis, -2)  # (P, Q, U, 3), same order as ``occ``
    weights = person.to(centres.dtype)  # (B, P, Q, U)
    total = weights.flatten(1).sum(1).clamp_min(1)  # (B,)
    centre = torch.einsum("bpqu,pqud->bd", weights, centres) / total[:, None]  # (B, 3)
    level = centres[0, 0, :, up_axis]  # (U,) voxel centre heights
    has = person.flatten(1, 2).any(1)  # (B, U) levels holding person voxels
    inf = level.new_tensor(float("inf"))
    low = torch.where(has, level, inf).amin(1) - voxel_m / 2
    high = torch.where(has, level, -inf).amax(1) + voxel_m / 2
    zero = centre.new_zeros(())
    return PersonLocation(torch.where(found[:, None], centre, zero), torch.where(found, low, zero),
                          torch.where(found, high, zero), volume_m3, found)
