"""Voxel tables: where the centres of one fixed voxel grid fall in every view of one rig, so that the visual hull of
any silhouettes over that grid is a gather and a count (the person search's hull, every frame the same grid). The
caller holds the table (a ``Detector`` owns one)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from limbtorch._check import check_floating, check_positive, check_shape
from limbtorch.cameras import CameraRig
from limbtorch.carving._common import _LENGTH, _check_boxes, _check_masks, _min_views, _own_pixels, _padded
from limbtorch.carving._walk import _pixel_index, _view_set
from limbtorch.carving.hull import _CHUNK_POINTS, Hull
from limbtorch.carving.table import _same_cameras

__all__ = ["VoxelTable", "table_bytes", "voxel_table"]

_MAX_TABLE_BYTES = 2 ** 30  # a table beyond this is refused before it is made


@dataclass(frozen=True)
class VoxelTable:
    """The voxel centres of a grid over ``box`` (as ``visual_hull`` lays it out) and the pixel each falls on in
    every view, for the voxels that fall inside at least ``min_views`` views' own images (the others can never be
    in a hull that needs that many views).

    Attributes:
        box: (2, 3) [min_xyz, max_xyz], metres, the grid's box (min corner = voxel (0, 0, 0)'s).
        voxel_m: voxel side, metres.
        sizes: (X, Y, Z) voxels per axis.
        voxels: (N,) int64 flat indices into X * Y * Z of the voxels kept, ascending.
        pixels: (V, N) int32 (int64 for very large rigs): each kept voxel's centre's pixel, a flat index into one
            frame's stacked padded masks (V x (H+2) x (W+2); ``_pixel_index``, the carving's one projection: not
            valid there or outside the image lands on the ring of background).
        min_views: the fewest views a hull looked up here may need.
        rig: the cameras the table was built for.
    """

    box: Tensor
    voxel_m: float
    sizes: tuple[int, int, int]
    voxels: Tensor
    pixels: Tensor
    min_views: int
    rig: CameraRig = field(repr=False)

    def matches(self, rig: CameraRig, box: Tensor, voxel_m: float) -> bool:
        """Whether the table holds this grid (``box`` at ``voxel_m``) of these cameras: no read-back when ``box`` is
        the table's own tensor and ``rig`` its own rig, else up to five (``torch.equal`` of the cameras and box)."""
        if voxel_m != self.voxel_m or not _same_cameras(self.rig, rig) or box.shape != self.box.shape:
            return False
        return box is self.box or torch.equal(box.to(self.box), self.box)

    def hull(self, masks: Tensor, min_views: int | None = None) -> Hull:
        """The visual hull of (B, V, H, W) (or (V, H, W)) bool ``masks`` over the table's grid: the voxels whose
        centre falls on foreground in at least ``min_views`` views (default: every view; at least the table's
        ``min_views``), the same voxels as ``visual_hull(masks, rig, box, voxel_m, min_views=min_views)``."""
        if isinstance(masks, Tensor) and masks.dim() == 3:
            masks = masks[None]
        _check_masks(masks, self.rig)
        need = _min_views(min_views, self.rig)
        if need < self.min_views:
            raise ValueError(f"min_views: this table keeps the voxels inside at least {self.min_views} views, got "
                             f"min_views={need}; build it with voxel_table(..., min_views={need})")
        b, v = masks.shape[:2]
        occupied = torch.zeros(b, math.prod(self.sizes), dtype=torch.bool, device=masks.device)
        if b and self.voxels.numel():
            padded = _padded(_own_pixels(masks, self.rig)).reshape(b, -1).view(torch.uint8)  # (B, V*(H+2)*(W+2))
            fg = padded.index_select(1, self.pixels.view(-1)).view(b, v, -1)  # (B, V, N) 0/1
            count = fg.sum(1, dtype=torch.uint8 if v < 256 else torch.int32)  # (B, N)
            occupied.index_copy_(1, self.voxels, count >= need)
        return Hull(occupied.view(b, *self.sizes), self.box[0].clone(), self.voxel_m)


def voxel_table(rig: CameraRig, box: Tensor, voxel_m: float, *, min_views: int | None = None) -> VoxelTable:
    """The ``VoxelTable`` of the grid over ``box`` at ``voxel_m`` (``visual_hull``'s grid) for ``rig``, keeping the
    voxels inside at least ``min_views`` views (default: every view). ValueError for a table over
    ``_MAX_TABLE_BYTES`` (1 GiB)."""
    box, sizes, size_bytes, wide = _layout(rig, box, voxel_m)
    need = _min_views(min_views, rig)
    if size_bytes > _MAX_TABLE_BYTES:
        raise ValueError(f"voxel_m: {voxel_m} m makes a grid of {list(sizes)} voxels, a table of "
                         f"{size_bytes / 2 ** 30:.1f} GiB for {rig.num_views} views (at most "
                         f"{_MAX_TABLE_BYTES // 2 ** 30} GiB); pass a larger voxel_m or a smaller box")
    v = rig.num_views
    axes = [box[0, d] + (torch.arange(n, device=rig.device, dtype=rig.dtype) + 0.5) * voxel_m
            for d, n in enumerate(sizes)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).t()  # (3, X*Y*Z)
    views = _view_set(rig, box.new_zeros(3), tuple(range(v)))  # world points: a = 0, b = R p
    one = box.new_ones(())
    pixels = torch.cat([_pixel_index(one, (views.rotation @ centres[:, s:s + _CHUNK_POINTS]).transpose(0, 1), views,
                                     wide=wide)
                        for s in range(0, centres.shape[1], _CHUNK_POINTS)], 1)  # (V, X*Y*Z), as visual_hull's
    interior = _padded(rig.own_pixels()[None])[0].reshape(-1)  # (V*(H+2)*(W+2),) False on the ring
    inside = interior.index_select(0, pixels.view(-1).long()).view(v, -1).sum(0)  # (X*Y*Z,) views it falls in
    voxels = (inside >= need).nonzero()[:, 0]
    return VoxelTable(box, float(voxel_m), sizes, voxels, pixels.index_select(1, voxels).contiguous(), need, rig)


def table_bytes(rig: CameraRig, box: Tensor, voxel_m: float) -> int:
    """The most bytes ``voxel_table(rig, box, voxel_m)`` holds (every voxel kept: its pixels and index), to decide
    before building it; the build itself needs some three times that while it projects the grid."""
    return _layout(rig, box, voxel_m)[2]


def _layout(rig: CameraRig, box: Tensor, voxel_m: float) -> tuple[Tensor, tuple[int, int, int], int, bool]:
    """The arguments checked; the box in the rig's dtype and on its device, the grid's voxels per axis (as
    ``visual_hull``'s), the table's most bytes (each voxel's V pixel indices and its int64 index) and whether its
    pixel indices need int64 (one read-back: the box's check)."""
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    check_shape(box, "2 3", "box")
    check_floating(box, "box")
    check_positive(voxel_m, "voxel_m", _LENGTH)
    box = box.to(device=rig.device, dtype=rig.dtype)
    sizes = tuple(max(1, math.ceil(e / voxel_m - 1e-6)) for e in _check_boxes(box[None], "box")[1])
    (h, w), v = rig.max_image_size, rig.num_views
    wide = v * (h + 2) * (w + 2) >= 2 ** 31
    return box, sizes, math.prod(sizes) * (v * (8 if wide else 4) + 8), wide  # type: ignore[return-value]
