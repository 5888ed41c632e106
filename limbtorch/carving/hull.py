"""The dense visual hull (coarse-to-fine, exact at voxel centres) and the hull sampler built on it.

A point is *silhouette-consistent* when it projects onto a foreground pixel in every view: in front of the
camera, inside the distortion's monotonic radius and inside that camera's own image (``CameraRig.project``'s
validity), rounded to the nearest pixel (``floor(u + 0.5)``, pixel centres at integers).

References:
    Laurentini. The visual hull concept for silhouette-based image understanding, PAMI 1994.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_floating, check_positive, check_shape
from limbtorch.cameras import MIN_DEPTH_M, CameraRig
from limbtorch.carving._common import _LENGTH, _check_boxes, _check_masks, _Draws, _min_views, _own_pixels, _padded
from limbtorch.carving._walk import _pixel_index, _project_views, _view_set, _ViewSet

__all__ = ["Hull", "lattice_box", "visual_hull"]

_CHUNK_POINTS = 1 << 16  # points projected at a time: keeps the (chunk, V) temporaries in cache (5x faster)
_EMPTY, _FULL, _UNSURE = 0, 1, 2
_MAX_GRID_BYTES = 2 ** 31  # frames x voxels (one state byte each) beyond this is refused before allocation


@dataclass(frozen=True)
class Hull:
    """A dense voxel carving: the voxels whose centres are silhouette-consistent.

    Voxel (i, j, k) spans ``origin + [i, j, k] * voxel_m`` to ``origin + [i + 1, j + 1, k + 1] * voxel_m``
    (origin = the box's min corner); its centre is at ``origin + ([i, j, k] + 0.5) * voxel_m``.

    Attributes:
        occupied: (B, X, Y, Z) bool.
        origin: (3,) min corner of voxel (0, 0, 0), world frame, metres.
        voxel_m: voxel side, metres.
    """

    occupied: Tensor
    origin: Tensor
    voxel_m: float

    def centres(self) -> Tensor:
        """(X, Y, Z, 3) centres of all voxels, world frame, metres."""
        axes = [self.origin[d] + (torch.arange(n, device=self.origin.device, dtype=self.origin.dtype) + 0.5)
                * self.voxel_m for d, n in enumerate(self.occupied.shape[1:])]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)

    def points(self, frame: int = 0) -> Tensor:
        """(N, 3) centres of the occupied voxels of one frame (a ragged result, for pictures and export)."""
        return self.centres()[self.occupied[frame]]

    def bounds(self) -> tuple[Tensor, Tensor]:
        """Bounding boxes of the occupied voxels (their full extent, not their centres).

        Returns:
            (B, 2, 3) boxes [min_xyz, max_xyz] (zeros for empty frames) and (B,) bool, False for empty frames.
        """
        occ = self.occupied
        lo, hi = [], []
        for d in range(3):  # the three axes
            any_d = occ.any(dim=[a for a in (1, 2, 3) if a != d + 1])  # (B, n_d)
            idx = torch.arange(any_d.shape[1], device=occ.device)
            first = torch.where(any_d, idx, any_d.shape[1]).amin(1)
            last = torch.where(any_d, idx, -1).amax(1)
            lo.append(self.origin[d] + first.to(self.origin.dtype) * self.voxel_m)
            hi.append(self.origin[d] + (last + 1).to(self.origin.dtype) * self.voxel_m)
        nonempty = occ.flatten(1).any(1)
        box = torch.stack([torch.stack(lo, -1), torch.stack(hi, -1)], 1)  # (B, 2, 3)
        return torch.where(nonempty[:, None, None], box, box.new_zeros(())), nonempty

    def contains(self, points: Tensor) -> Tensor:
        """Whether (B, N, 3) points (world frame, metres; frame b's in frame b's hull) lie in an occupied voxel:
        (B, N) bool, False outside the grid."""
        sizes = torch.tensor(self.occupied.shape[1:], device=points.device)
        ijk = ((points - self.origin.to(points)) / self.voxel_m).floor()  # (B, N, 3)
        inside = ((ijk >= 0) & (ijk < sizes)).all(-1)  # False for NaN and far-away points
        ijk = torch.where(inside[..., None], ijk, 0.0).long()
        flat = (ijk[..., 0] * sizes[1] + ijk[..., 1]) * sizes[2] + ijk[..., 2]  # (B, N)
        return torch.gather(self.occupied.flatten(1), 1, flat) & inside

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Hull:
        """A copy on ``device`` with the origin cast to ``dtype``."""
        return Hull(self.occupied.to(device=device), self.origin.to(device=device, dtype=dtype), self.voxel_m)


def visual_hull(masks: Tensor, rig: CameraRig, box: Tensor, voxel_m: float, *, coarse: int = 8,
                min_views: int | None = None) -> Hull:
    """Dense carving: every voxel centre of a box tested against every view's silhouette.

    Exact, but coarse-to-fine: cells of ``coarse``^3 voxels are first settled as a whole where a bound on how
    far their voxel centres can project from the cell centre (depth, distortion slope) and a summed-area table
    of each mask prove them all background in some view, or all foreground in every view; unsettled cells are
    split in eight and tried again, down to single voxels along the silhouette boundaries, which are tested
    exactly. ``coarse=1`` tests every voxel.

    Args:
        masks: (B, V, H, W) or (V, H, W) bool, (H, W) = ``rig.max_image_size``.
        rig: the V cameras.
        box: (2, 3) [min_xyz, max_xyz], metres; the grid starts at min and covers the box
            (ceil(extent / voxel_m) voxels per axis).
        voxel_m: voxel side, metres.
        coarse: voxels per cell side of the first pass, a power of two (the result does not depend on it).
        min_views: a voxel is kept where its centre is foreground in at least this many views (default: all V,
            the visual hull; fewer tolerates views whose silhouette misses part of the person).

    Returns:
        ``Hull`` with occupied (B, X, Y, Z) (B = 1 for (V, H, W) masks).
    """
    if isinstance(masks, Tensor) and masks.dim() == 3:
        masks = masks[None]
    _check_masks(masks, rig)
    check_shape(box, "2 3", "box")
    check_floating(box, "box")
    check_positive(voxel_m, "voxel_m", _LENGTH)
    need = _min_views(min_views, rig)
    masks = _own_pixels(masks, rig)
    box = box.to(device=rig.device, dtype=rig.dtype)
    sizes = [max(1, math.ceil(e / voxel_m - 1e-6)) for e in _check_boxes(box[None], "box")[1]]  # one read-back
    if not isinstance(coarse, int) or coarse < 1 or coarse & (coarse - 1):
        raise ValueError(f"coarse: expected a power of two (1, 2, 4, ...), got {coarse!r}")
    if math.prod(sizes) >= 2 ** 31 or masks.shape[0] * math.prod(sizes) > _MAX_GRID_BYTES:
        raise ValueError(f"voxel_m: {voxel_m} m makes a grid of {sizes} voxels for {masks.shape[0]} frames (at most "
                         f"2^31 voxels and {_MAX_GRID_BYTES // 2 ** 30} GiB of occupancy, checked before it is made); "
                         "pass a larger voxel_m, a smaller box (millimetres read as metres?) or fewer frames at once")
    if masks.shape[0] == 0:
        return Hull(torch.zeros(0, *sizes, dtype=torch.bool, device=rig.device), box[0].clone(), float(voxel_m))
    occupied = _hull_occupancy(masks, rig, box[0], sizes, float(voxel_m), coarse, need)  # (B, X, Y, Z)
    return Hull(occupied, box[0].clone(), float(voxel_m))


def _hull_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n: int, voxel_m: float,
                     draws: _Draws, min_views: int | None = None) -> tuple[Tensor, Tensor]:
    """The hull sampler (``sample_candidates(sampler="hull")``) in (B, L, 2, 3) ``boxes``: points (B, L, n, 3) and
    valid (B, L, n)."""
    union = lattice_box(boxes.reshape(-1, 2, 3), voxel_m)  # (2, 3) on the world lattice: the same voxels in any batch
    hull = visual_hull(masks, rig, union, voxel_m, min_views=min_views)
    centres = hull.centres().reshape(-1, 3)  # (X*Y*Z, 3)
    inside = ((centres >= boxes[..., None, 0, :]) & (centres <= boxes[..., None, 1, :])).all(-1)  # (B, L, X*Y*Z)
    eligible = hull.occupied.flatten(1)[:, None] & inside  # (B, L, X*Y*Z)
    lattice = (centres / voxel_m).floor().long() + (1 << 20)  # (X*Y*Z, 3) each voxel's world lattice cell
    cell = (lattice[:, 0] << 42) + (lattice[:, 1] << 21) + lattice[:, 2]  # a name that does not depend on the grid
    limb = torch.arange(boxes.shape[1], device=cell.device)[:, None]
    keys = draws.uniform_at(cell * 64 + limb, tuple(eligible.shape), eligible.device)  # (wraps: only a name)
    k = min(n, keys.shape[-1])
    top, idx = keys.masked_fill(~eligible, -1.0).topk(k, dim=-1)  # (B, L, k) random order
    points, valid = centres[idx], top >= 0  # (B, L, k, 3), (B, L, k)
    points = torch.where(valid[..., None], points, points.new_zeros(()))
    pad = n - k
    return torch.nn.functional.pad(points, (0, 0, 0, pad)), torch.nn.functional.pad(valid, (0, pad))


def lattice_box(boxes: Tensor, voxel_m: float) -> Tensor:
    """(2, 3) the box spanning (N, 2, 3) ``boxes``, grown to the world lattice of side ``voxel_m`` (corners at integer
    multiples of it), so that a grid over it has the same voxel centres whatever else the boxes hold."""
    lo = torch.floor(boxes[:, 0].amin(0) / voxel_m) * voxel_m
    hi = torch.ceil(boxes[:, 1].amax(0) / voxel_m) * voxel_m
    return torch.stack([lo, torch.maximum(hi, lo + voxel_m)])


def _hull_occupancy(masks: Tensor, rig: CameraRig, origin: Tensor, sizes: list[int], voxel_m: float,
                    coarse: int, min_views: int) -> Tensor:
    """(B, X, Y, Z) occupancy of voxel centres: ``_settle`` the grid, then test what is left voxel by voxel."""
    views = _view_set(rig, origin.new_zeros(3), tuple(range(rig.num_views)))  # world points: a = 0, b = R p
    state, ijk, pending = _settle(masks, rig, views, origin, sizes, voxel_m, coarse, min_views,
                                  whole=False)  # (B, X*Y*Z), ...
    occ = state == _FULL
    if ijk.shape[0]:
        pts = (origin[:, None] + (ijk.t().to(rig.dtype) + 0.5) * voxel_m).contiguous()  # (3, n)
        exact = _consistent_shared(pts, masks, views, min_views)  # (B, n)
        occ[:, _flat(ijk, sizes)] |= exact & pending
    return occ.reshape(masks.shape[0], *sizes)


def _settle(masks: Tensor, rig: CameraRig, views: _ViewSet, origin: Tensor, sizes: list[int], cell_m: float,
            coarse: int, min_views: int, *,
            whole: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Settle the cells of a grid (side ``cell_m``, min corner ``origin``) coarse to fine.

    Blocks of c^3 cells (c = coarse, coarse / 2, ...) are classified by ``_classify_cells``; unsettled blocks
    split in eight. ``whole=True``: a cell stands for every point inside it, and single cells are classified
    too; ``whole=False``: a cell stands for its centre (a voxel), and the last level left open is c = 2.

    Returns:
        state (B, X*Y*Z) int8 (_EMPTY, _FULL; cells still open are _EMPTY there), the open cells ijk (n, 3)
        int64 and pending (B, n) bool: cell n is open in frame b.
    """
    b, dev = masks.shape[0], rig.device
    state = torch.zeros(b, sizes[0] * sizes[1] * sizes[2], dtype=torch.int8, device=dev)
    limit = torch.tensor(sizes, device=dev)
    sat, bounds = _summed_area(masks), rig.distortion_bounds
    c = coarse
    axes = [torch.arange(math.ceil(n / c), device=dev) for n in sizes]
    ijk = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)  # (M, 3) block indices
    pending = torch.ones(b, ijk.shape[0], dtype=torch.bool, device=dev)  # (B, M) block m open in frame b
    while c >= (1 if whole else 2):  # levels of the coarse-to-fine pass (log2(coarse) of them)
        centres = origin + (ijk.to(rig.dtype) * c + c / 2) * cell_m  # (M, 3) block centres
        radius = math.sqrt(3) / 2 * (c if whole else c - 1) * cell_m
        st = _classify_cells(centres, radius, masks, sat, rig, views, bounds, min_views)  # (B, M)
        frame, cell = ((st == _FULL) & pending).nonzero().unbind(-1)  # every cell of these blocks is in
        sub = (ijk[cell, None] * c + _cube(c, dev)).reshape(-1, 3)  # (k*c^3, 3)
        ok = (sub < limit).all(-1)
        state[frame.repeat_interleave(c ** 3)[ok], _flat(sub[ok], sizes)] = _FULL
        unsure = (st == _UNSURE) & pending  # (B, M)
        keep = unsure.any(0)
        ijk, pending = ijk[keep], unsure[:, keep]
        if c == 1:
            break
        ijk = (ijk[:, None] * 2 + _cube(2, dev)).reshape(-1, 3)  # (8K, 3) children, half the size
        pending = pending.repeat_interleave(8, dim=1)
        c //= 2
        inside = (ijk * c < limit).all(-1)
        ijk, pending = ijk[inside], pending[:, inside]
    return state, ijk, pending


def _cube(c: int, device: torch.device) -> Tensor:
    """(c^3, 3) int64 offsets of the voxels of a cell of side c."""
    sub = torch.arange(c, device=device)
    return torch.stack(torch.meshgrid(sub, sub, sub, indexing="ij"), -1).reshape(-1, 3)


def _flat(ijk: Tensor, sizes: list[int]) -> Tensor:
    """Flat index into (X, Y, Z) of (n, 3) voxel indices."""
    return (ijk[:, 0] * sizes[1] + ijk[:, 1]) * sizes[2] + ijk[:, 2]


def _consistent_shared(pts: Tensor, masks: Tensor, views: _ViewSet, min_views: int) -> Tensor:
    """(B, N) bool: the same (3, N) world points foreground in at least ``min_views`` views of each frame (projected
    once, by
    the carving's one fast projection, ``_pixel_index``, with a = the world origin, t = 1, b = R p)."""
    padded = _padded(masks)
    b, flat, per_frame = masks.shape[0], padded.reshape(-1), padded[0].numel()
    frames = torch.arange(b, device=pts.device)[:, None, None] * per_frame  # (B, 1, 1)
    one = pts.new_ones(())
    out = []
    for s in range(0, pts.shape[1], _CHUNK_POINTS):  # memory chunks
        rotated = (views.rotation @ pts[:, s:s + _CHUNK_POINTS]).transpose(0, 1)  # (3, V, m) R p in each view
        idx = _pixel_index(one, rotated, views, wide=True)  # (V, m) into one frame's stacked padded masks
        fg = torch.take(flat, idx + frames).view(torch.uint8)  # (B, V, m)
        out.append(fg.amin(1).bool() if min_views == fg.shape[1] else fg.sum(1) >= min_views)  # (B, m)
    return torch.cat(out, 1)


def _summed_area(masks: Tensor) -> Tensor:
    """(B, V, H+1, W+1) int32 summed-area tables of (B, V, H, W) masks (a zero row and column first)."""
    b, v, h, w = masks.shape
    sat = torch.zeros(b, v, h + 1, w + 1, dtype=torch.int32, device=masks.device)
    sat[:, :, 1:, 1:] = masks
    return sat.cumsum_(3).cumsum_(2)


def _classify_cells(centres: Tensor, radius_m: float, masks: Tensor, sat: Tensor, rig: CameraRig, views: _ViewSet,
                    bounds: tuple[Tensor, Tensor], min_views: int) -> Tensor:
    """Settle balls of ``radius_m`` around (M, 3) centres against (B, V, H, W) masks, conservatively.

    Each view bounds the distance in pixels between the projection of the centre and that of any point of
    the ball (a point at depth z >= z_c - rho moves the normalised image point by at most
    rho (1 + |q_c|) / (z_c - 2 rho), which the distortion stretches by at most its largest slope, times the
    focal length), turns it into the rectangle of pixels those points can round to, and counts the mask's
    foreground there with a summed-area table.

    Returns:
        (B, M) int8: _EMPTY (no point of the ball is foreground in some view), _FULL (every point is
        foreground in every view), _UNSURE.
    """
    b, n_views, h, w = masks.shape
    rotated = (views.rotation @ centres.t()).transpose(0, 1)  # (3, V, M)
    col, row, z, r2, _ = _project_views(centres.new_ones(()), rotated, views, depth=True)  # (V, M) each
    u, v, z, r2 = (col - 1.5).t(), (row - 1.5).t(), z.t(), r2.t()  # (M, V): u, v pixels; z clamped at MIN_DEPTH_M
    slope, r_lim = bounds  # (V,), (V,) from CameraRig.distortion_bounds
    r = r2.clamp_min(0).sqrt()
    dq = radius_m * (1 + r) / (z - 2 * radius_m).clamp_min(1e-12)  # (M, V) normalised displacement
    sure = (z > 2 * radius_m + MIN_DEPTH_M) & (r + dq <= r_lim)
    reach = torch.where(sure, dq * slope * rig.K[:, :2, :2].diagonal(dim1=1, dim2=2).amax(-1) * 1.05 + 1e-6, 0.0)
    big = float(4 * (h + w))  # rectangles are clipped: keep the arithmetic finite and exact
    cols = [((u + s * reach).clamp(-big, big) + 0.5).floor().long() for s in (-1, 1)]  # (M, V) first, last
    rows = [((v + s * reach).clamp(-big, big) + 0.5).floor().long() for s in (-1, 1)]
    size = rig.image_size  # (V, 2)
    c0, c1 = cols[0].clamp_min(0), torch.minimum(cols[1], size[:, 1] - 1)
    r0, r1 = rows[0].clamp_min(0), torch.minimum(rows[1], size[:, 0] - 1)
    nonempty = (c0 <= c1) & (r0 <= r1)
    c0, c1, r0, r1 = (torch.where(nonempty, t, 0) for t in (c0, c1, r0, r1))
    flat = sat.reshape(b, -1)
    base = torch.arange(n_views, device=masks.device) * ((h + 1) * (w + 1))  # (V,)

    def at(row: Tensor, col: Tensor) -> Tensor:  # (B, M, V) table entries
        return flat[:, (base + row * (w + 1) + col).flatten()].reshape(b, *row.shape)

    count = at(r1 + 1, c1 + 1) - at(r0, c1 + 1) - at(r1 + 1, c0) + at(r0, c0)  # (B, M, V)
    count = torch.where(nonempty, count, 0)
    whole = (cols[0] >= 0) & (rows[0] >= 0) & (cols[1] < size[:, 1]) & (rows[1] < size[:, 0])  # (M, V)
    area = (cols[1] - cols[0] + 1) * (rows[1] - rows[0] + 1)
    if min_views == n_views:
        empty = (sure & (count == 0)).any(-1)  # (B, M)
        full = (sure & whole & (count == area)).all(-1)
    else:  # k of V: empty where more than V - k views are surely empty, full where k are surely full
        empty = (sure & (count == 0)).sum(-1) > n_views - min_views
        full = (sure & whole & (count == area)).sum(-1) >= min_views
    return torch.where(empty, _EMPTY, torch.where(full, _FULL, _UNSURE)).to(torch.int8)
