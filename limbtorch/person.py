"""Where the person is, from the silhouettes alone (the coarse visual hull's largest blob: its centre and height),
and the limb search regions relative to it.

The same estimator runs on training and test frames, so each limb's region is learned relative to the located
person (with the estimator's own bias and noise) and searched wherever the person stands: ``PersonSearch``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_non_negative, check_positive, check_shape, check_tensor
from limbtorch.cameras import CameraRig
from limbtorch.carving import VoxelTable, visual_hull, voxel_table

__all__ = ["INNER_MARGIN_M", "PersonLocation", "PersonSearch", "fit_person_search", "locate_person"]

INNER_MARGIN_M = 0.02  # a limb's learned clearance from the person's axis: the least seen in training, less this
_COARSE = 4  # the hull's first cells, voxels a side (one person in a room: 13.9 ms against 15.7 ms at 8, the same hull)


@dataclass(frozen=True)
class PersonLocation:
    """The person in each of B frames.

    Attributes:
        centre: (B, 3) centroid of the person's hull voxels, world frame, metres (zeros where not found).
        low: (B,) the hull's lowest and high (B,) its highest extent along the up axis, metres (the feet, the head).
        volume_m3: (B,) the hull's volume, cubic metres.
        found: (B,) bool: a blob of a person's volume (``min_volume_m3`` to ``max_volume_m3``) was found.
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
                  radius_m: float = 0.6, min_volume_m3: float = 0.01, max_volume_m3: float = 1.0,
                  min_views: int | None = None, table: VoxelTable | None = None) -> PersonLocation:
    """Locate the person in every frame: the visual hull of the silhouettes over ``volume`` at ``voxel_m``; on the
    floor plane, the square of half-side ``radius_m`` / 2 holding the most hull voxels seeds the person, and every
    hull voxel within ``radius_m`` of the seed across the floor is theirs (a second
    person, a shadow or a stray blob elsewhere is left out); their voxels give the centre and the height.

    Args:
        masks: (B, V, H, W) bool silhouettes, (H, W) = ``rig.max_image_size``.
        rig: the V cameras.
        volume: (2, 3) [min_xyz, max_xyz] box the person can be in (e.g. the capture area), metres.
        voxel_m: the hull's voxel side, metres.
        up_axis: the world axis that points up (0, 1 or 2: x, y or z; the built-in capture's is z).
        radius_m: horizontal radius around the seed (the densest square of half-side radius_m / 2) within which the
            hull voxels are the person's.
        min_volume_m3: a smaller blob is no person (``found`` False; its frame gives no centre).
        max_volume_m3: nor is a larger one (a person's hull is 0.1-0.2 m^3 at 0.1 m voxels from 4 views; an
            all-black or overexposed frame reads as foreground everywhere and fills the volume: ~3 m^3).
        min_views: passed to ``visual_hull`` (default: every view).
        table: a ``voxel_table(rig, volume, voxel_m)`` to look the hull up in instead (the same voxels, faster
            when reused).

    Returns:
        ``PersonLocation`` of the B frames; empty silhouettes give found False, never an error.
    """
    check_shape(volume, "2 3", "volume")
    check_positive(voxel_m, "voxel_m", "a positive length in metres")
    check_positive(radius_m, "radius_m", "a positive length in metres")
    check_positive(min_volume_m3, "min_volume_m3", "a positive volume in cubic metres")
    check_positive(max_volume_m3, "max_volume_m3", "a positive volume in cubic metres")
    _check_up_axis(up_axis)
    if table is None:
        hull = visual_hull(masks, rig, volume, voxel_m, min_views=min_views,
                           coarse=_COARSE)  # the same voxels at any coarse
    elif not isinstance(table, VoxelTable):
        raise TypeError(f"table: expected a VoxelTable (voxel_table(rig, volume, voxel_m)) or None, got "
                        f"{type(table).__name__}")
    elif not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    elif not table.matches(rig, volume, voxel_m):
        raise ValueError(f"table: expected a voxel table of this rig, volume and voxel_m ({voxel_m} m), got one of "
                         f"{table.rig} over {table.box.tolist()} at {table.voxel_m} m; build it with "
                         "voxel_table(rig, volume, voxel_m)")
    else:
        hull = table.hull(masks, min_views)
    occ = hull.occupied.movedim(up_axis + 1, -1)  # (B, P, Q, U): two floor axes, then up
    columns = occ.sum(-1, dtype=torch.float32)  # (B, P, Q) voxels per floor cell
    reach = max(1, round(radius_m / voxel_m))
    core = max(1, round(radius_m / (2 * voxel_m)))  # the seed's window: smaller than the gap between two people
    dense = torch.nn.functional.avg_pool2d(columns[:, None], 2 * core + 1, stride=1, padding=core,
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
    found = (volume_m3 >= min_volume_m3) & (volume_m3 <= max_volume_m3)
    # The centroid from exact integer index sums (the same in any batch, unlike a float matmul's blocking).
    total = count.clamp_min(1)  # (B,)
    axes = [a for a in range(3) if a != up_axis] + [up_axis]  # the world axis of each dim of ``person``
    centre = torch.zeros(b, 3, dtype=hull.origin.dtype, device=occ.device)
    for dim, axis in enumerate(axes):
        others = [d + 1 for d in range(3) if d != dim]
        per_index = person.sum(others)  # (B, n) int64 voxels at each index along the dim
        index_sum = (per_index * torch.arange(per_index.shape[1], device=occ.device)).sum(1)  # (B,) exact
        centre[:, axis] = hull.origin[axis] + (index_sum.to(centre.dtype) / total + 0.5) * voxel_m
    level = hull.origin[up_axis] + (torch.arange(occ.shape[-1], device=occ.device, dtype=centre.dtype) + 0.5
                                    ) * voxel_m  # (U,) voxel centre heights
    has = person.flatten(1, 2).any(1)  # (B, U) levels holding person voxels
    inf = level.new_tensor(float("inf"))
    low = torch.where(has, level, inf).amin(1) - voxel_m / 2
    high = torch.where(has, level, -inf).amax(1) + voxel_m / 2
    zero = centre.new_zeros(())
    return PersonLocation(torch.where(found[:, None], centre, zero), torch.where(found, low, zero),
                          torch.where(found, high, zero), volume_m3, found)


@dataclass(frozen=True)
class PersonSearch:
    """Each limb's search region relative to the located person (learned by ``fit_person_search``).

    Attributes:
        regions: (L, 2, 3) each limb's box [min_xyz, max_xyz] relative to the person's centre
            (``PersonLocation.centre``), world axes, metres. Across the floor it is a square about the centre (the
            limb's farthest training offset plus a margin): the person's heading is not estimated, so a region
            holds the limb whichever way the person faces; along the up axis it spans the training offsets.
        volume: (2, 3) the box the person is looked for in, world frame, metres.
        up_axis: the world axis that points up (0, 1 or 2).
        inner: (L,) each limb's clearance from the person's vertical axis through the centre, across the floor,
            metres: the least that training showed, less ``INNER_MARGIN_M`` (the arms keep 0.16-0.21 m off it on the
            built-in capture; the head and calves 0). None: none learned (model files before format 5).
    """

    regions: Tensor
    volume: Tensor
    up_axis: int
    inner: Tensor | None = None

    def __post_init__(self) -> None:
        check_tensor(self.regions, "regions")
        check_shape(self.regions, "L 2 3", "regions")
        check_shape(self.volume, "2 3", "volume")
        _check_up_axis(self.up_axis)
        for name, box in (("regions", self.regions), ("volume", self.volume)):
            if not bool(torch.isfinite(box).all()) or bool((box[..., 0, :] > box[..., 1, :]).any()):
                raise ValueError(f"{name}: expected finite [min_xyz, max_xyz] with min <= max")
        if self.inner is not None:
            check_tensor(self.inner, "inner")
            check_shape(self.inner, f"{self.regions.shape[0]}", "inner")
            if not bool(((self.inner >= 0) & (self.inner < math.inf)).all()):
                raise ValueError("inner: expected non-negative finite clearances in metres")

    def locate(self, masks: Tensor, rig: CameraRig, voxel_m: float, min_views: int | None = None,
               table: VoxelTable | None = None) -> PersonLocation:
        """``locate_person`` in this search's volume, along its up axis (``table``: one from ``self.table``)."""
        return locate_person(masks, rig, self.volume.to(rig.dtype), voxel_m=voxel_m, up_axis=self.up_axis,
                             min_views=min_views, table=table)

    def table(self, rig: CameraRig, voxel_m: float, min_views: int | None = None) -> VoxelTable:
        """The voxel table of this search's volume at ``voxel_m`` for ``rig`` (``locate``'s hull as a lookup)."""
        return voxel_table(rig, self.volume.to(rig.dtype), voxel_m, min_views=min_views)

    def boxes(self, where: PersonLocation) -> Tensor:
        """(B, L, 2, 3) every limb's search box in each frame, world frame, metres: its region about the person's
        centre. A frame where nobody was found gets empty boxes (a point at the volume's min corner)."""
        regions = self.regions.to(where.centre)
        boxes = where.centre[:, None, None, :] + regions  # (B, L, 2, 3)
        nowhere = self.volume[0].to(where.centre).expand_as(boxes)
        return torch.where(where.found[:, None, None, None], boxes, nowhere)

    def off_axis(self, points: Tensor, where: PersonLocation) -> Tensor:
        """(B, L, N) bool: whether each limb's points (B, L, N, 3) keep its ``inner`` clearance from the vertical
        axis through the person's centre (``where``, the B frames' location), across the floor; all True without a
        learned clearance and in a frame where nobody was found."""
        check_shape(points, f"{where.centre.shape[0]} {self.regions.shape[0]} N 3", "points")
        if self.inner is None:
            return torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
        floor = [a for a in range(3) if a != self.up_axis]
        offset = points[..., floor] - where.centre[:, None, None, floor].to(points)  # (B, L, N, 2)
        clear = offset.norm(dim=-1) >= self.inner.to(points)[:, None]
        return clear | ~where.found[:, None, None]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> PersonSearch:
        """A copy on ``device`` / in ``dtype``."""
        return PersonSearch(self.regions.to(device=device, dtype=dtype), self.volume.to(device=device, dtype=dtype),
                            self.up_axis, None if self.inner is None else self.inner.to(device=device, dtype=dtype))


def fit_person_search(centres: Tensor, where: PersonLocation, volume: Tensor, up_axis: int, margin_m: float
                      ) -> PersonSearch:
    """Learn each limb's region relative to the located person from training frames.

    Args:
        centres: (T, L, 3) true limb centres, world frame, metres (NaN: the limb is missing in that frame).
        where: the person located in the same T frames (``locate_person``; frames where nobody was found are
            left out).
        volume: (2, 3) the box the person is looked for in.
        up_axis: the world axis that points up.
        margin_m: growth of every region on each side, metres.

    Returns:
        ``PersonSearch``: across the floor the square of half-side (farthest offset + margin) about the centre,
        along the up axis the span of the offsets grown by the margin; each limb's ``inner`` clearance the nearest
        its centre came to the centre's vertical axis, less ``INNER_MARGIN_M`` (at least 0). ValueError when nobody
        was found in any frame, or a limb has no finite centre in the frames where the person was found.
    """
    check_shape(centres, "T L 3", "centres")
    check_non_negative(margin_m, "margin_m", "a non-negative finite distance")
    _check_up_axis(up_axis)
    if where.centre.shape[0] != centres.shape[0]:
        raise ValueError(f"where: expected the person located in the {centres.shape[0]} frames of centres, got "
                         f"{where.centre.shape[0]}")
    if not bool(where.found.any()):
        raise ValueError("where: no person was found in any training frame (empty or inconsistent silhouettes)")
    offsets = centres[where.found] - where.centre[where.found, None].to(centres)  # (T', L, 3)
    seen = torch.isfinite(offsets).all(-1)  # (T', L)
    unseen = (~seen).all(0).nonzero()[:, 0].tolist()
    if unseen:
        raise ValueError(f"centres: limbs {unseen} have no finite centre in the frames where the person was found")
    floor = [a for a in range(3) if a != up_axis]
    radial = offsets[..., floor].norm(dim=-1)  # (T', L) distance from the centre's vertical axis
    reach = torch.where(seen, radial, 0.0).amax(0) + margin_m  # (L,)
    inner = (torch.where(seen, radial, torch.inf).amin(0) - INNER_MARGIN_M).clamp_min(0)  # (L,)
    up = offsets[..., up_axis]
    inf = up.new_tensor(float("inf"))
    lo, hi = torch.where(seen, up, inf).amin(0) - margin_m, torch.where(seen, up, -inf).amax(0) + margin_m
    regions = torch.zeros(offsets.shape[1], 2, 3, dtype=centres.dtype, device=centres.device)
    regions[:, 0, floor], regions[:, 1, floor] = -reach[:, None], reach[:, None]
    regions[:, 0, up_axis], regions[:, 1, up_axis] = lo, hi
    return PersonSearch(regions, volume.to(centres), up_axis, inner)


def _check_up_axis(up_axis: object) -> None:
    if isinstance(up_axis, bool) or up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis: expected 0, 1 or 2 (x, y or z up), got {up_axis!r}")
