"""Space carving: ray-box intersection, silhouette-consistent candidate search, dense visual hull.

A point is *silhouette-consistent* when it projects onto a foreground pixel in every view: in front of the
camera, inside the distortion's monotonic radius and inside that camera's own image (``CameraRig.project``'s
validity), rounded to the nearest pixel (``floor(u + 0.5)``, pixel centres at integers).

References:
    Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models, 2004
    (section 5: random foreground pixel -> ray -> box segment -> fixed steps from the midpoint outwards).
    Laurentini. The visual hull concept for silhouette-based image understanding, PAMI 1994.
    Kay, Kajiya. Ray tracing complex scenes, SIGGRAPH 1986 (the slab test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import as_generator, check_count, check_positive, check_same_device, check_shape, check_tensor
from limbtorch._lens import _box_interval, _distort, _distortion_bounds, _silhouette_boxes
from limbtorch._ray_walk import _R2_CAP, _groups, _step_range, _walk_group
from limbtorch.cameras import _MIN_DEPTH_M, CameraRig

__all__ = ["Candidates", "Hull", "RayTable", "ray_box_intersect", "ray_table", "reproject_hull", "sample_candidates",
           "visual_hull"]

_LENGTH = "a positive length in metres"  # what step_m and voxel_m must be

_CHUNK_POINTS = 1 << 16  # points projected at a time: keeps the (chunk, V) temporaries in cache (5x faster)
_RAY_TABLE_CHUNK = 1 << 16  # pixels back-projected at a time by ray_table


@dataclass(frozen=True)
class Candidates:
    """Silhouette-consistent candidate points per frame and limb (padded; ``valid`` marks the real ones).

    Attributes:
        points: (B, L, N, 3) world frame, metres; zeros where not valid. For the ray sampler N = R * S (R rays,
            S steps per ray from the segment midpoint outwards: offsets 0, +1, -1, +2, ... steps) and
            ``points[b, l, r * S + s]`` is step s of ray r.
        valid: (B, L, N) bool: on the ray's segment inside the limb box and foreground in every view.
    """

    points: Tensor
    valid: Tensor

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Candidates:
        """A copy on ``device`` with points cast to ``dtype``."""
        return Candidates(self.points.to(device=device, dtype=dtype), self.valid.to(device=device))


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

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Hull:
        """A copy on ``device`` with the origin cast to ``dtype``."""
        return Hull(self.occupied.to(device=device), self.origin.to(device=device, dtype=dtype), self.voxel_m)


@dataclass(frozen=True)
class RayTable:
    """Back-projected rays of every pixel of every view, computed once per rig (``ray_table``).

    Attributes:
        directions: (V, H, W, 3) unit ray directions, world frame ((H, W) = the rig's ``max_image_size``).
        valid: (V, H, W) bool: inside the camera's own image and the ray reprojects onto its pixel.
        normalized: (V, H, W, 2) the rays in their camera's frame as undistorted normalised coordinates
            (x / z, y / z).
    """

    directions: Tensor
    valid: Tensor
    normalized: Tensor


def ray_table(rig: CameraRig) -> RayTable:
    """Rays of all pixel centres of all views (``rig.rays`` in chunks); pass it to ``sample_candidates``."""
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    h, w = rig.max_image_size
    v = rig.num_views
    view = torch.arange(v, device=rig.device).repeat_interleave(h * w)  # (V*H*W,)
    pix = torch.arange(h * w, device=rig.device).repeat(v)
    pixels = torch.stack([pix % w, pix // w], -1).to(rig.dtype)  # (V*H*W, 2) (u, v)
    dirs, ok = [], []
    for s in range(0, view.numel(), _RAY_TABLE_CHUNK):  # memory chunks
        _, d, good = rig.rays(view[s:s + _RAY_TABLE_CHUNK], pixels[s:s + _RAY_TABLE_CHUNK], return_valid=True)
        dirs.append(d)
        ok.append(good)
    inside = _valid_pixels(rig)  # (V, H, W)
    directions = torch.cat(dirs).reshape(v, h, w, 3)
    cam = torch.einsum("vab,vhwb->vhwa", rig.R, directions)  # (V, H, W, 3)
    return RayTable(directions, torch.cat(ok).reshape(v, h, w) & inside, cam[..., :2] / cam[..., 2:])


def ray_box_intersect(origins: Tensor, dirs: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Intersect half-lines ``origin + t * dir`` (t >= 0) with axis-aligned boxes (slab method).

    Zero direction components (and subnormal ones, whose reciprocal overflows) are handled explicitly (no
    0 * inf, no NaN gradients), a ray starting inside its box has ``t_near = 0``, an all-zero direction hits
    (with t_near = t_far = 0) when its origin is inside, a degenerate box (min > max on some axis) is never
    hit, and infinite bounds make slabs and half-spaces (``t_far`` is inf where the ray never leaves).

    Args:
        origins: (*, 3) ray origins, world frame, metres; finite.
        dirs: (*, 3) directions (need not be unit; t is in units of their length); finite.
        boxes: (*, 2, 3) boxes [min_xyz, max_xyz], +-inf allowed, not NaN; all three broadcast together.

    Returns:
        t_near: (*) entry parameter, >= 0 (0 where not hit).
        t_far: (*) exit parameter (0 where not hit).
        hit: (*) bool.
    """
    check_shape(origins, "* 3", "origins")
    check_shape(dirs, "* 3", "dirs")
    check_shape(boxes, "* 2 3", "boxes")
    for name, x in (("origins", origins), ("dirs", dirs), ("boxes", boxes)):
        if not x.is_floating_point():
            raise TypeError(f"{name}: expected a floating-point tensor, got dtype {x.dtype}")
    for name, x in (("origins", origins), ("dirs", dirs)):
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if bool(boxes.isnan().any()):
        raise ValueError("boxes: expected numbers (+-inf bounds make half-spaces), got NaN")
    return _ray_box(origins, dirs, boxes)


def _ray_box(origins: Tensor, dirs: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``ray_box_intersect`` without the checks (rays of NaN directions are not hit)."""
    lo, hi = boxes[..., 0, :], boxes[..., 1, :]
    zero = torch.isinf(1.0 / dirs.detach())  # zero components, and subnormal ones whose reciprocal overflows
    inv = 1.0 / dirs.masked_fill(zero, 1.0)  # finite, and so is its gradient (no 0 * inf from the unused branch)
    t1, t2 = (lo - origins) * inv, (hi - origins) * inv  # (*, 3)
    inf = inv.new_tensor(math.inf)
    edge = torch.where((origins >= lo) & (origins <= hi), -inf, inf)  # a zero component: all or nothing
    t_near = torch.where(zero, edge, torch.minimum(t1, t2)).amax(-1).clamp_min(0.0)
    t_far = torch.where(zero, -edge, torch.maximum(t1, t2)).amin(-1)
    hit = (t_near <= t_far) & (lo <= hi).all(-1)
    t_far = torch.where(zero.all(-1), t_near, t_far)  # an all-zero direction: the segment is its origin
    zeros = torch.zeros_like(t_near)
    return torch.where(hit, t_near, zeros), torch.where(hit, t_far, zeros), hit


def sample_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float,
                      generator: torch.Generator | int, *, max_steps: int | None = None, sampler: str = "rays",
                      rays: RayTable | None = None, voxel_m: float | None = None) -> Candidates:
    """Silhouette-consistent candidates for every frame and limb at once (the paper's carving search).

    ``sampler="rays"``: for every frame and limb draw ``n_rays`` (view uniform, then a foreground pixel of it
    uniform), back-project the pixel centres, clip each ray to that limb's box, step along the segment from
    its midpoint outwards (offsets 0, +1, -1, +2, ... times ``step_m``) and keep the points that are
    foreground in every view. ``sampler="hull"``: draw N of the voxel centres of the dense hull
    (``visual_hull`` at ``voxel_m``, default ``step_m``) that lie in the limb's box, uniformly without
    replacement (all of them, padded, when fewer). Both give N = n_rays * S.

    Args:
        masks: (B, V, H, W) bool silhouettes, (H, W) = ``rig.max_image_size``; pixels outside a camera's own
            image are ignored.
        rig: the V cameras (points are computed in its dtype).
        boxes: (L, 2, 3) limb boxes [min_xyz, max_xyz], metres.
        n_rays: R, rays per frame and limb.
        step_m: step along the rays, metres.
        generator: a ``torch.Generator`` (or an int seed for a CPU one); draws are made on its device.
        max_steps: S, steps per ray; default ``1 + 2 * floor(d / (2 step_m))`` with d the longest box diagonal
            (every segment fits).
        sampler: "rays" or "hull".
        rays: a ``ray_table(rig)`` to look rays up instead of back-projecting (faster when reused).
        voxel_m: voxel side of the hull sampler (default ``step_m``).

    Returns:
        ``Candidates`` with points (B, L, N, 3) and valid (B, L, N); an empty silhouette, a box no ray crosses
        or a box behind the cameras gives no valid candidates.
    """
    dims = _check_masks(masks, rig)
    check_shape(boxes, "L 2 3", "boxes", dims)
    _check_boxes(boxes)
    check_count(n_rays, "n_rays")
    check_positive(step_m, "step_m", _LENGTH)
    if sampler not in ("rays", "hull"):
        raise ValueError(f"sampler: expected 'rays' or 'hull', got {sampler!r}")
    boxes = boxes.to(device=rig.device, dtype=rig.dtype)
    if max_steps is None:
        max_steps = _steps_to_cover(boxes, step_m)
    else:
        check_count(max_steps, "max_steps")
    n_padded = dims["B"] * boxes.shape[0] * n_rays * max_steps
    if n_padded >= 2 ** 31:
        raise ValueError(f"step_m: {step_m} m makes S = {max_steps} steps per ray, B x L x n_rays x S = {n_padded} "
                         "padded candidates (at most 2^31); pass a larger step_m, fewer n_rays or a max_steps")
    gen = as_generator(generator)
    if rays is not None and not isinstance(rays, RayTable):
        raise TypeError(f"rays: expected a RayTable (ray_table(rig)) or None, got {type(rays).__name__}")
    if n_padded == 0:  # no frames or no limbs
        return Candidates(torch.zeros(dims["B"], boxes.shape[0], n_rays * max_steps, 3, dtype=rig.dtype,
                                      device=rig.device),
                          torch.zeros(dims["B"], boxes.shape[0], n_rays * max_steps, dtype=torch.bool,
                                      device=rig.device))
    masks = _own_pixels(masks, rig)
    if sampler == "hull":
        vox = step_m if voxel_m is None else voxel_m
        check_positive(vox, "voxel_m", _LENGTH)
        return _hull_candidates(masks, rig, boxes, n_rays * max_steps, vox, gen)
    if rays is not None and (rays.directions.shape[:3] != masks.shape[1:] or rays.directions.device != rig.device
                             or rays.directions.dtype != rig.dtype or rays.normalized.shape[:3] != masks.shape[1:]
                             or rays.normalized.dtype != rig.dtype or rays.normalized.device != rig.device):
        raise ValueError(f"rays: expected a ray table of this rig, (V, H, W) = {tuple(masks.shape[1:])}, "
                         f"{rig.dtype} on {rig.device}; got {tuple(rays.directions.shape[:3])}, "
                         f"{rays.directions.dtype} on {rays.directions.device}")
    return _ray_candidates(masks, rig, boxes, n_rays, step_m, max_steps, gen, rays)


def _steps_to_cover(boxes: Tensor, step_m: float) -> int:
    """Steps from the midpoint outwards that cover every segment of (L, 2, 3) boxes: 1 + 2 floor(d / 2 step)
    with d the longest box diagonal (1 for no boxes)."""
    if boxes.shape[0] == 0:
        return 1
    diag = float((boxes[:, 1] - boxes[:, 0]).norm(dim=-1).max())
    return 1 + 2 * int(math.floor(diag / (2 * step_m) + 1e-9))


def _search_compact(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float,
                    generator: torch.Generator, rays: RayTable | None = None) -> tuple[Tensor, Tensor]:
    """The valid candidates of ``sample_candidates(masks, rig, boxes, n_rays, step_m, generator, rays=rays)``,
    compact rather than padded (what the detector consumes; inputs are not checked again).

    Returns:
        group (M,) int64: frame * L + limb of each candidate, in no particular order, and points (M, 3), metres.
    """
    boxes = boxes.to(device=rig.device, dtype=rig.dtype)
    n_steps = _steps_to_cover(boxes, step_m)
    index, points = _ray_search(_own_pixels(masks, rig), rig, boxes, n_rays, step_m, n_steps, generator, rays)
    return torch.div(index, n_rays * n_steps, rounding_mode="floor"), points


def _ray_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float, n_steps: int,
                    gen: torch.Generator, table: RayTable | None) -> Candidates:
    """The ray sampler in the padded (B, L, R * S) layout of ``Candidates``."""
    b, n_limbs = masks.shape[0], boxes.shape[0]
    index, found = _ray_search(masks, rig, boxes, n_rays, step_m, n_steps, gen, table)
    points = torch.zeros(b * n_limbs * n_rays * n_steps, 3, dtype=rig.dtype, device=rig.device)
    valid = torch.zeros(b * n_limbs * n_rays * n_steps, dtype=torch.bool, device=rig.device)
    points.index_copy_(0, index, found)
    valid.index_fill_(0, index, True)
    return Candidates(points.reshape(b, n_limbs, -1, 3), valid.reshape(b, n_limbs, -1))


def _ray_search(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float, n_steps: int,
                gen: torch.Generator, table: RayTable | None) -> tuple[Tensor, Tensor]:
    """The ray sampler's valid candidates, compact (what ``sample_candidates`` pads).

    Draws the rays of every frame and limb and clips them to the limb boxes; steps are counted from each
    segment's midpoint (step s is offset k = 0, +1, -1, +2, ... times ``step_m``, s < S = ``n_steps``). With
    a ray table each segment is first cut to the part that projects into every other view's silhouette box
    (``_silhouette_boxes``, ``_box_interval``: only steps that would fail are left out, see ``_pixel_margin``).
    Only the steps left on each segment are made (``_step_range``), in chunks of rays of one frame and one
    source view (``_groups``), tested by ``_walk_group``.

    Returns:
        index (M,) int64 flat indices into (B * L, R * S), in no particular order, and points (M, 3), metres.
    """
    b, v, h, w = masks.shape
    n_limbs = boxes.shape[0]
    u = torch.rand(2, b, n_limbs, n_rays, generator=gen, device=gen.device).to(rig.device, torch.float64)
    view, pixel, ok, fg, counts = _draw_pixels(masks, u[0], u[1])  # (B, L, R) each, (F,), (B*V,)
    if table is not None:
        flat_pixel = (view * (h * w) + pixel).flatten()  # (B*L*R,) into the table's (V*H*W) pixels
        dirs = table.directions.reshape(-1, 3).index_select(0, flat_pixel).reshape(b, n_limbs, n_rays, 3)
        ok = ok & table.valid.reshape(-1).index_select(0, flat_pixel).reshape(ok.shape)
    else:
        pix = torch.stack([pixel % w, pixel // w], -1).to(rig.dtype).reshape(-1, 2)  # (B*L*R, 2) (u, v)
        _, dirs, good = rig.rays(view.reshape(-1), pix, return_valid=True)
        dirs, ok = dirs.reshape(b, n_limbs, n_rays, 3), ok & good.reshape(ok.shape)
    own = view.flatten()
    origins = rig.centers.index_select(0, own).reshape(dirs.shape)  # (B, L, R, 3)
    t_near, t_far, hit = _ray_box(origins, dirs, boxes[:, None])  # (B, L, R); NaN directions (not ok) miss
    depth = (rig.R[:, 2].index_select(0, own).reshape(dirs.shape) * dirs).sum(-1)  # (B, L, R) own depth per unit t
    frame = torch.arange(b, device=rig.device).repeat_interleave(n_limbs * n_rays)  # (B*L*R,)
    lo, hi = t_near, t_far
    boxes_2d = _silhouette_boxes(masks, rig, table, fg, counts) if table is not None else None
    if boxes_2d is not None:  # only the part of each segment that projects into every view's silhouette box
        cull_lo, cull_hi = _box_interval(rig, view.reshape(b, -1), dirs.reshape(b, -1, 3), boxes_2d)
        lo, hi = torch.maximum(lo, cull_lo.view_as(lo)), torch.minimum(hi, cull_hi.view_as(hi))
    mid, first, count = _step_range(t_near, t_far, lo, hi, depth, step_m, n_steps)
    count = torch.where(ok & hit & (depth > 0), count.clamp_min(0), 0).long().flatten()  # (B*L*R,) steps per ray
    # Per ray, as rows (one gather per chunk): mid, first k, step count, direction.
    per_ray = torch.cat([torch.stack([mid, first, count.view_as(mid).to(mid.dtype)]),
                         dirs.permute(3, 0, 1, 2)]).reshape(6, -1)  # (6, B*L*R)
    padded = _padded(masks).flatten(2)  # (B, V, (H+2)*(W+2))
    index, points = [], []
    for f, cam, chunks in _groups(count, frame * v + own, v):
        ray, step, pts = _walk_group(per_ray, chunks, cam, padded[f], rig, step_m)
        index.append(ray * n_steps + step)
        points.append(pts)
    if not index:
        return torch.zeros(0, dtype=torch.int64, device=rig.device), dirs.new_zeros(0, 3)
    return torch.cat(index), torch.cat(points)


def _draw_pixels(masks: Tensor, u_view: Tensor, u_pix: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Uniform view, then uniform foreground pixel of it, by inverse CDF over all masks at once.

    Returns view (B, L, R) int64, flat pixel index (B, L, R) int64 in [0, H*W), ok (B, L, R) bool (False when
    the drawn view has no foreground), the foreground pixels (F,) int64, flat into (B, V, H, W), in order, and
    their count per frame and view (B*V,).
    """
    b, v, h, w = masks.shape
    fg = _true_indices(masks.flatten())  # (F,) the foreground pixels of every frame and view, in order
    start = torch.searchsorted(fg, torch.arange(b * v + 1, device=masks.device) * (h * w))  # (B*V+1,)
    counts = start[1:] - start[:-1]  # (B*V,) foreground pixels per frame and view
    view = (u_view * v).long().clamp_max(v - 1)  # (B, L, R); u_* are float64 uniforms in [0, 1)
    key = (torch.arange(b, device=masks.device)[:, None, None] * v + view).flatten()  # (B*L*R,) frame * V + view
    cnt = counts.index_select(0, key)
    rank = torch.minimum((u_pix.flatten() * cnt).long(), cnt - 1).clamp_min(0)  # rank of the pixel in its view
    target = start.index_select(0, key) + rank  # (B*L*R,) global rank among all foreground pixels
    flat = fg.index_select(0, target.clamp_max(max(fg.numel() - 1, 0))) if fg.numel() else torch.zeros_like(target)
    pixel = (flat - key * (h * w)).clamp(0, h * w - 1)
    return view, pixel.reshape(view.shape), (cnt > 0).reshape(view.shape), fg, counts


def _true_indices(mask: Tensor) -> Tensor:
    """``mask.nonzero()[:, 0]`` for a sparse 1-D bool tensor (silhouettes): (K,) int64, ascending. On the CPU by
    way of 8-byte words: ``nonzero`` of the int64 words, mostly zero, then of the bytes of the nonzero ones
    (2x faster than torch's bool ``nonzero`` at 2 % foreground; slower for dense masks)."""
    head = mask.numel() // 8 * 8
    if mask.device.type != "cpu" or not mask.is_contiguous() or mask.storage_offset() % 8 or head == 0:
        return mask.nonzero()[:, 0]
    words = mask[:head].view(torch.uint8).view(torch.int64)
    hit = words.nonzero()[:, 0]
    byte = words.index_select(0, hit).view(torch.uint8).nonzero()[:, 0]
    found = hit.index_select(0, byte >> 3).mul_(8).add_(byte & 7)
    if head == mask.numel():
        return found
    return torch.cat([found, mask[head:].nonzero()[:, 0].add_(head)])


def _hull_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n: int, voxel_m: float,
                     gen: torch.Generator) -> Candidates:
    union = torch.stack([boxes[:, 0].amin(0), boxes[:, 1].amax(0)])  # (2, 3)
    hull = visual_hull(masks, rig, union, voxel_m)
    centres = hull.centres().reshape(-1, 3)  # (X*Y*Z, 3)
    inside = ((centres >= boxes[:, None, 0]) & (centres <= boxes[:, None, 1])).all(-1)  # (L, X*Y*Z)
    eligible = hull.occupied.flatten(1)[:, None] & inside  # (B, L, X*Y*Z)
    keys = torch.rand(eligible.shape, generator=gen, device=gen.device).to(eligible.device)
    k = min(n, keys.shape[-1])
    top, idx = keys.masked_fill(~eligible, -1.0).topk(k, dim=-1)  # (B, L, k) random order
    points, valid = centres[idx], top >= 0  # (B, L, k, 3), (B, L, k)
    points = torch.where(valid[..., None], points, points.new_zeros(()))
    pad = n - k
    return Candidates(torch.nn.functional.pad(points, (0, 0, 0, pad)), torch.nn.functional.pad(valid, (0, pad)))


def visual_hull(masks: Tensor, rig: CameraRig, box: Tensor, voxel_m: float, *, coarse: int = 8) -> Hull:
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

    Returns:
        ``Hull`` with occupied (B, X, Y, Z) (B = 1 for (V, H, W) masks).
    """
    if isinstance(masks, Tensor) and masks.dim() == 3:
        masks = masks[None]
    _check_masks(masks, rig)
    check_shape(box, "2 3", "box")
    _check_boxes(box[None], "box")
    check_positive(voxel_m, "voxel_m", _LENGTH)
    masks = _own_pixels(masks, rig)
    box = box.to(device=rig.device, dtype=rig.dtype)
    sizes = [max(1, math.ceil(float(e) / voxel_m - 1e-6)) for e in (box[1] - box[0])]
    if not isinstance(coarse, int) or coarse < 1 or coarse & (coarse - 1):
        raise ValueError(f"coarse: expected a power of two (1, 2, 4, ...), got {coarse!r}")
    if math.prod(sizes) >= 2 ** 31:
        raise ValueError(f"voxel_m: {voxel_m} m makes a grid of {sizes} voxels (at most 2^31); pass a larger voxel_m")
    if masks.shape[0] == 0:
        return Hull(torch.zeros(0, *sizes, dtype=torch.bool, device=rig.device), box[0].clone(), float(voxel_m))
    occupied = _hull_occupancy(masks, rig, box[0], sizes, float(voxel_m), coarse)  # (B, X, Y, Z)
    return Hull(occupied, box[0].clone(), float(voxel_m))


def _hull_occupancy(masks: Tensor, rig: CameraRig, origin: Tensor, sizes: list[int], voxel_m: float,
                    coarse: int) -> Tensor:
    """(B, X, Y, Z) occupancy of voxel centres: ``_settle`` the grid, then test what is left voxel by voxel."""
    state, ijk, pending = _settle(masks, rig, origin, sizes, voxel_m, coarse, whole=False)  # (B, X*Y*Z), ...
    occ = state == _FULL
    if ijk.shape[0]:
        pts = (origin[:, None] + (ijk.t().to(rig.dtype) + 0.5) * voxel_m).contiguous()  # (3, n)
        exact = _consistent_shared(pts, masks, rig)  # (B, n)
        occ[:, _flat(ijk, sizes)] |= exact & pending
    return occ.reshape(masks.shape[0], *sizes)


def _settle(masks: Tensor, rig: CameraRig, origin: Tensor, sizes: list[int], cell_m: float, coarse: int, *,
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
    sat, bounds = _summed_area(masks), _distortion_bounds(rig)
    c = coarse
    axes = [torch.arange(math.ceil(n / c), device=dev) for n in sizes]
    ijk = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)  # (M, 3) block indices
    pending = torch.ones(b, ijk.shape[0], dtype=torch.bool, device=dev)  # (B, M) block m open in frame b
    while c >= (1 if whole else 2):  # levels of the coarse-to-fine pass (log2(coarse) of them)
        centres = origin + (ijk.to(rig.dtype) * c + c / 2) * cell_m  # (M, 3) block centres
        radius = math.sqrt(3) / 2 * (c if whole else c - 1) * cell_m
        st = _classify_cells(centres, radius, masks, sat, rig, bounds)  # (B, M)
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


def reproject_hull(hull: Hull, rig: CameraRig) -> Tensor:
    """Silhouettes of the hull in every view: each voxel drawn as the bounding rectangle of its projected cube.

    Only surface voxels are drawn (occupied with an empty 26-neighbour, or at the grid border): from a camera
    outside the grid they hide the interior. A voxel covers the pixels whose centres lie inside the bounding
    rectangle of its 8 projected corners, and always the pixel of its centre; a corner that is not validly
    projected (behind the camera, beyond the distortion's fold) leaves only the centre pixel.

    Args:
        hull: a ``Hull`` (B, X, Y, Z).
        rig: the V cameras.

    Returns:
        (B, V, H, W) bool, (H, W) = ``rig.max_image_size``.
    """
    if not isinstance(hull, Hull):
        raise TypeError(f"hull: expected a Hull, got {type(hull).__name__}")
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    occ = hull.occupied.to(rig.device)
    n_views, (h, w) = rig.num_views, rig.max_image_size
    x = torch.nn.functional.pad(occ.to(torch.float32)[:, None], (1, 1, 1, 1, 1, 1))  # (B, 1, X+2, Y+2, Z+2)
    interior = -torch.nn.functional.max_pool3d(-x, 3, stride=1)[:, 0] > 0.5  # (B, X, Y, Z) all 27 occupied
    surface = (occ & ~interior).nonzero()  # (M, 4) frame, i, j, k (ragged: a picture helper)
    out = torch.zeros(occ.shape[0], n_views, h, w, dtype=torch.bool, device=rig.device)
    if surface.shape[0] == 0:
        return out
    origin = hull.origin.to(device=rig.device, dtype=rig.dtype)
    corner = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=rig.device,
                          dtype=rig.dtype)  # (8, 3)
    grid = torch.cat([corner, corner.new_full((1, 3), 0.5)])  # (9, 3): corners, then the centre
    per = max(1, _CHUNK_POINTS // 9)
    for s in range(0, surface.shape[0], per):  # memory chunks
        vox = surface[s:s + per]
        pts = origin + (vox[:, None, 1:].to(rig.dtype) + grid) * hull.voxel_m  # (m, 9, 3)
        u, v, ok = _project_uv(pts.reshape(-1, 3), rig)  # (m*9, V) each
        u, v, ok = (t.reshape(-1, 9, n_views) for t in (u, v, ok))
        good = ok[:, :8].all(1)  # (m, V) every corner projected
        inf = torch.full_like(u[:, :8], math.inf)
        lo_u = torch.where(good, torch.where(ok[:, :8], u[:, :8], inf).amin(1).ceil(), 1.0)  # (m, V) pixel cols
        hi_u = torch.where(good, torch.where(ok[:, :8], u[:, :8], -inf).amax(1).floor(), 0.0)
        lo_v = torch.where(good, torch.where(ok[:, :8], v[:, :8], inf).amin(1).ceil(), 1.0)
        hi_v = torch.where(good, torch.where(ok[:, :8], v[:, :8], -inf).amax(1).floor(), 0.0)
        size = rig.image_size.to(u.dtype)
        lo_u, lo_v = lo_u.clamp(0, None), lo_v.clamp(0, None)
        hi_u, hi_v = torch.minimum(hi_u, size[:, 1] - 1), torch.minimum(hi_v, size[:, 0] - 1)
        base = (vox[:, 0, None] * n_views + torch.arange(n_views, device=rig.device)) * (h * w)  # (m, V)
        span = int(max(float((hi_u - lo_u).amax()), float((hi_v - lo_v).amax()), 0.0)) + 1
        steps = torch.arange(span, device=rig.device, dtype=u.dtype)
        sub = max(1, _CHUNK_POINTS * 16 // (n_views * span * span))
        for t in range(0, vox.shape[0], sub):  # memory chunks (voxels near a camera cover many pixels)
            cols = lo_u[t:t + sub, :, None, None] + steps[None, :]  # (m', V, 1, k)
            rows = lo_v[t:t + sub, :, None, None] + steps[:, None]  # (m', V, k, 1)
            inside = (cols <= hi_u[t:t + sub, :, None, None]) & (rows <= hi_v[t:t + sub, :, None, None])
            flat = base[t:t + sub, :, None, None] + rows.long() * w + cols.long()  # (m', V, k, k)
            out.view(-1)[flat[inside]] = True
        centre = torch.where(ok[:, 8], (v[:, 8] + 0.5).floor() * w + (u[:, 8] + 0.5).floor(), 0.0).long()
        inside_c = ok[:, 8] & _inside_pixel(u[:, 8], v[:, 8], rig)
        out.view(-1)[(base + centre)[inside_c]] = True
    return out


# ---------------------------------------------------------------------- projection and lookup
# The model of ``CameraRig.project`` (OpenCV distortion; valid = in front, inside the monotonic radius, inside
# the camera's own image), written out for speed in a views x points layout: rows are views, so per-view
# constants broadcast as (V, 1) and every operation runs over contiguous points.


def _project_soa(pts: Tensor, rig: CameraRig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """u, v (pixels), depth z and squared normalised radius r2, each (V, M), of (3, M) world points."""
    xc = torch.addmm(rig.t.reshape(-1, 1), rig.R.reshape(-1, 3), pts).view(rig.num_views, 3, -1)  # (V, 3, M)
    z = xc[:, 2]
    iz = z.clamp_min(_MIN_DEPTH_M).reciprocal()
    x, y = xc[:, 0] * iz, xc[:, 1] * iz  # (V, M) normalised
    r2 = torch.addcmul(x * x, y, y)
    xd, yd = _distort(x, y, r2.clamp_max(_R2_CAP), rig.dist[..., None])
    u = xd.mul_(rig.K[:, 0, 0, None]).add_(rig.K[:, 0, 2, None])  # (V, M); in place: (V, 1) operands are cheap
    v = yd.mul_(rig.K[:, 1, 1, None]).add_(rig.K[:, 1, 2, None])
    return u, v, z, r2


def _project_full(points: Tensor, rig: CameraRig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """u, v, z, r2 of (M, 3) points, each (M, V)."""
    out = _project_soa(points.t().contiguous(), rig)
    return tuple(t.t() for t in out)  # type: ignore[return-value]


def _project_uv(points: Tensor, rig: CameraRig) -> tuple[Tensor, Tensor, Tensor]:
    """u (M, V), v (M, V) pixels of (M, 3) points and validity without the image bounds (M, V)."""
    u, v, z, r2 = _project_full(points, rig)
    return u, v, (z > _MIN_DEPTH_M) & (r2 <= rig.valid_radius.square())


def _inside_pixel(u: Tensor, v: Tensor, rig: CameraRig) -> Tensor:
    """(M, V) bool: the nearest pixel ``floor(u + 0.5)``, ``floor(v + 0.5)`` lies in each camera's own image."""
    col, row = (u + 0.5).floor(), (v + 0.5).floor()
    size = rig.image_size.to(u.dtype)
    return (col >= 0) & (row >= 0) & (col < size[:, 1]) & (row < size[:, 0])


def _padded(masks: Tensor) -> Tensor:
    """(B, V, H+2, W+2) masks with a ring of background, so clamped pixel indices need no bounds test."""
    return torch.nn.functional.pad(masks, (1, 1, 1, 1))


def _pixel_index_soa(pts: Tensor, padded: Tensor, rig: CameraRig) -> tuple[Tensor, Tensor]:
    """(V, M) int64 indices into one frame of ``padded`` (view offsets included) of the nearest pixels of
    (3, M) points, and (V, M) bool validity apart from the image bounds (out-of-image points land on the ring
    or in the padding of smaller cameras, both background)."""
    hp, wp = padded.shape[-2:]
    u, v, z, r2 = _project_soa(pts, rig)
    ok = (z > _MIN_DEPTH_M) & (r2 <= rig.valid_radius.square()[:, None])
    col = u.add_(1.5).clamp_(0, wp - 1).to(torch.int32)  # floor(u + 0.5) + 1: truncation = floor here
    row = v.add_(1.5).clamp_(0, hp - 1).to(torch.int32)
    views = torch.arange(rig.num_views, device=pts.device, dtype=torch.int32)[:, None]
    return row.mul_(wp).add_(col).add_(views * (hp * wp)).long(), ok


def _consistent_shared(pts: Tensor, masks: Tensor, rig: CameraRig) -> Tensor:
    """(B, N) bool: the same (3, N) points tested against the masks of every frame (projected once)."""
    padded = _padded(masks)
    b, flat, per_frame = masks.shape[0], padded.reshape(-1), padded[0].numel()
    frames = torch.arange(b, device=pts.device)[:, None, None] * per_frame  # (B, 1, 1)
    out = []
    for s in range(0, pts.shape[1], _CHUNK_POINTS):  # memory chunks
        idx, ok = _pixel_index_soa(pts[:, s:s + _CHUNK_POINTS], padded, rig)  # (V, m)
        fg = torch.take(flat, idx + frames) & ok  # (B, V, m)
        out.append(fg.view(torch.uint8).amin(1).bool())
    return torch.cat(out, 1)


_EMPTY, _FULL, _UNSURE = 0, 1, 2


def _summed_area(masks: Tensor) -> Tensor:
    """(B, V, H+1, W+1) int32 summed-area tables of (B, V, H, W) masks (a zero row and column first)."""
    b, v, h, w = masks.shape
    sat = torch.zeros(b, v, h + 1, w + 1, dtype=torch.int32, device=masks.device)
    sat[:, :, 1:, 1:] = masks
    return sat.cumsum_(3).cumsum_(2)


def _classify_cells(centres: Tensor, radius_m: float, masks: Tensor, sat: Tensor, rig: CameraRig,
                    bounds: tuple[Tensor, Tensor]) -> Tensor:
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
    u, v, z, r2 = _project_full(centres, rig)  # (M, V)
    slope, r_lim = bounds  # (V,), (V,) from _distortion_bounds
    r = r2.clamp_min(0).sqrt()
    dq = radius_m * (1 + r) / (z - 2 * radius_m).clamp_min(1e-12)  # (M, V) normalised displacement
    sure = (z > 2 * radius_m + _MIN_DEPTH_M) & (r + dq <= r_lim)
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
    empty = (sure & (count == 0)).any(-1)  # (B, M)
    full = (sure & whole & (count == area)).all(-1)
    return torch.where(empty, _EMPTY, torch.where(full, _FULL, _UNSURE)).to(torch.int8)


# ---------------------------------------------------------------------- validation
def _own_pixels(masks: Tensor, rig: CameraRig) -> Tensor:
    """Masks with the padding of smaller cameras cleared (unchanged when every camera has the largest size)."""
    if all(size == rig.max_image_size for size in rig.sizes):
        return masks
    return masks & _valid_pixels(rig)


def _valid_pixels(rig: CameraRig) -> Tensor:
    """(V, H, W) bool: the pixels of the padded frame inside each camera's own image."""
    h, w = rig.max_image_size
    rows = torch.arange(h, device=rig.device)[None, :, None] < rig.image_size[:, 0, None, None]
    cols = torch.arange(w, device=rig.device)[None, None, :] < rig.image_size[:, 1, None, None]
    return rows & cols


def _check_masks(masks: Tensor, rig: CameraRig) -> dict[str, int]:
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    check_tensor(masks, "masks")
    h, w = rig.max_image_size
    dims = check_shape(masks, f"B {rig.num_views} {h} {w}", "masks")
    if masks.dtype != torch.bool:
        raise TypeError(f"masks: expected dtype torch.bool, got {masks.dtype}")
    check_same_device(masks, rig.K, "masks", "the rig")
    return dims


def _check_boxes(boxes: Tensor, name: str = "boxes") -> None:
    if not boxes.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {boxes.dtype}")
    if not torch.isfinite(boxes).all():
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if (boxes[:, 0] > boxes[:, 1]).any():
        raise ValueError(f"{name}: expected [min_xyz, max_xyz] with min <= max, got {boxes.tolist()}")
