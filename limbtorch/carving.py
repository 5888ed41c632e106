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

from limbtorch._check import check_same_device, check_shape, check_tensor
from limbtorch.cameras import _MIN_DEPTH_M, CameraRig

__all__ = ["Candidates", "Hull", "RayTable", "ray_box_intersect", "ray_table", "reproject_hull", "sample_candidates",
           "visual_hull"]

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
    """

    directions: Tensor
    valid: Tensor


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
    return RayTable(torch.cat(dirs).reshape(v, h, w, 3), torch.cat(ok).reshape(v, h, w) & inside)


def ray_box_intersect(origins: Tensor, dirs: Tensor, boxes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Intersect half-lines ``origin + t * dir`` (t >= 0) with axis-aligned boxes (slab method).

    Zero direction components are handled explicitly (no 0 * inf), a ray starting inside its box has
    ``t_near = 0``, an all-zero direction hits (with t_near = t_far = 0) when its origin is inside, and a
    degenerate box (min > max on some axis) is never hit.

    Args:
        origins: (*, 3) ray origins, world frame, metres.
        dirs: (*, 3) directions (need not be unit; t is in units of their length).
        boxes: (*, 2, 3) boxes [min_xyz, max_xyz]; all three broadcast together.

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
    lo, hi = boxes[..., 0, :], boxes[..., 1, :]
    zero = dirs == 0
    inv = 1.0 / torch.where(zero, torch.ones_like(dirs), dirs)
    t1, t2 = (lo - origins) * inv, (hi - origins) * inv  # (*, 3)
    inside = (origins >= lo) & (origins <= hi)  # a zero component: the slab is everything or nothing
    inf = torch.full_like(t1, math.inf)
    t_min = torch.where(zero, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
    t_max = torch.where(zero, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
    t_near = t_min.amax(-1).clamp_min(0.0)
    t_far = t_max.amin(-1)
    hit = (t_near <= t_far) & (lo <= hi).all(-1)
    t_far = torch.where(torch.isinf(t_far), t_near, t_far)  # a zero direction: the segment is its origin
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
    if not isinstance(n_rays, int) or isinstance(n_rays, bool) or n_rays < 1:
        raise ValueError(f"n_rays: expected a positive int, got {n_rays!r}")
    _check_positive(step_m, "step_m")
    if sampler not in ("rays", "hull"):
        raise ValueError(f"sampler: expected 'rays' or 'hull', got {sampler!r}")
    boxes = boxes.to(device=rig.device, dtype=rig.dtype)
    if max_steps is None:
        diag = float((boxes[:, 1] - boxes[:, 0]).norm(dim=-1).max())
        max_steps = 1 + 2 * int(math.floor(diag / (2 * step_m) + 1e-9))
    elif not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive int, got {max_steps!r}")
    gen = torch.Generator().manual_seed(generator) if isinstance(generator, int) else generator
    if not isinstance(gen, torch.Generator):
        raise TypeError(f"generator: expected a torch.Generator or an int seed, got {type(generator).__name__}")
    masks = masks & _valid_pixels(rig)
    if sampler == "hull":
        vox = step_m if voxel_m is None else voxel_m
        _check_positive(vox, "voxel_m")
        return _hull_candidates(masks, rig, boxes, n_rays * max_steps, vox, gen)
    if rays is not None and (rays.directions.shape[:3] != masks.shape[1:] or rays.directions.device != rig.device):
        raise ValueError(f"rays: expected a ray table of this rig (V, H, W) = {tuple(masks.shape[1:])} on "
                         f"{rig.device}, got {tuple(rays.directions.shape[:3])} on {rays.directions.device}")
    return _ray_candidates(masks, rig, boxes, n_rays, step_m, max_steps, gen, rays)


def _ray_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float, n_steps: int,
                    gen: torch.Generator, table: RayTable | None) -> Candidates:
    b, v, h, w = masks.shape
    n_limbs = boxes.shape[0]
    u = torch.rand(2, b, n_limbs, n_rays, generator=gen, device=gen.device).to(rig.device, torch.float64)
    view, pixel, ok = _draw_pixels(masks, u[0], u[1])  # (B, L, R) each
    if table is not None:
        dirs = table.directions[view, pixel // w, pixel % w]  # (B, L, R, 3)
        ok = ok & table.valid[view, pixel // w, pixel % w]
    else:
        pix = torch.stack([pixel % w, pixel // w], -1).to(rig.dtype).reshape(-1, 2)  # (B*L*R, 2) (u, v)
        _, dirs, good = rig.rays(view.reshape(-1), pix, return_valid=True)
        dirs, ok = dirs.reshape(b, n_limbs, n_rays, 3), ok & good.reshape(ok.shape)
    origins = rig.centers[view]  # (B, L, R, 3)
    t_near, t_far, hit = ray_box_intersect(origins, dirs, boxes[:, None])  # (B, L, R)
    k = torch.arange(n_steps, device=rig.device)
    offsets = torch.where(k % 2 == 1, (k + 1) // 2, -(k // 2)).to(rig.dtype) * step_m  # (S,) 0, +1, -1, +2, ...
    t = (0.5 * (t_near + t_far))[..., None] + offsets  # (B, L, R, S)
    inseg = (ok & hit)[..., None] & (t >= t_near[..., None]) & (t <= t_far[..., None])  # (B, L, R, S)
    points = origins[..., None, :] + t[..., None] * dirs[..., None, :]  # (B, L, R, S, 3)
    points = points.reshape(b, n_limbs * n_rays * n_steps, 3)  # (B, L*N, 3)
    valid = _consistent(points, inseg.reshape(b, -1), masks, rig)  # (B, L*N)
    points = torch.where(valid[..., None], points, points.new_zeros(()))
    n = n_rays * n_steps
    return Candidates(points.reshape(b, n_limbs, n, 3), valid.reshape(b, n_limbs, n))


def _draw_pixels(masks: Tensor, u_view: Tensor, u_pix: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Uniform view, then uniform foreground pixel of it, by inverse CDF over all masks at once.

    Returns view (B, L, R) int64, flat pixel index (B, L, R) int64 in [0, H*W), ok (B, L, R) bool (False when
    the drawn view has no foreground).
    """
    b, v, h, w = masks.shape
    counts = masks.flatten(2).sum(-1)  # (B, V)
    view = (u_view * v).long().clamp_max(v - 1)  # (B, L, R); u_* are float64 uniforms in [0, 1)
    frame = torch.arange(b, device=masks.device)[:, None, None]
    cnt = counts[frame, view]  # (B, L, R)
    rank = torch.minimum((u_pix * cnt).long(), cnt - 1).clamp_min(0)  # (B, L, R) rank of the pixel in its view
    start = (counts.flatten().cumsum(0) - counts.flatten()).reshape(b, v)  # (B, V) foreground before each view
    cum = masks.flatten().cumsum(0)  # (B*V*H*W,) running foreground count
    flat = torch.searchsorted(cum, (start[frame, view] + rank + 1).flatten()).reshape(view.shape)
    return view, (flat % (h * w)).clamp_max(h * w - 1), cnt > 0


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


def visual_hull(masks: Tensor, rig: CameraRig, box: Tensor, voxel_m: float) -> Hull:
    """Dense carving: every voxel centre of a box tested against every view's silhouette.

    Args:
        masks: (B, V, H, W) or (V, H, W) bool, (H, W) = ``rig.max_image_size``.
        rig: the V cameras.
        box: (2, 3) [min_xyz, max_xyz], metres; the grid starts at min and covers the box
            (ceil(extent / voxel_m) voxels per axis).
        voxel_m: voxel side, metres.

    Returns:
        ``Hull`` with occupied (B, X, Y, Z) (B = 1 for (V, H, W) masks).
    """
    if isinstance(masks, Tensor) and masks.dim() == 3:
        masks = masks[None]
    _check_masks(masks, rig)
    check_shape(box, "2 3", "box")
    _check_boxes(box[None], "box")
    _check_positive(voxel_m, "voxel_m")
    masks = masks & _valid_pixels(rig)
    box = box.to(device=rig.device, dtype=rig.dtype)
    sizes = [max(1, math.ceil(float(e) / voxel_m - 1e-6)) for e in (box[1] - box[0])]
    hull = Hull(masks.new_zeros(masks.shape[0], *sizes), box[0].clone(), float(voxel_m))
    centres = hull.centres().reshape(-1, 3)  # (X*Y*Z, 3)
    occupied = _consistent_shared(centres, masks, rig)  # (B, X*Y*Z)
    return Hull(occupied.reshape(masks.shape[0], *sizes), box[0].clone(), float(voxel_m))


def reproject_hull(hull: Hull, rig: CameraRig, *, subsamples: int | None = None) -> Tensor:
    """Silhouettes of the hull in every view: the voxels drawn as solid cubes.

    The surface voxels (occupied with an empty 26-neighbour or at the grid border; they hide the interior from
    any camera outside the grid) are sampled ``subsamples`` times per axis and splatted to their nearest
    pixels. The default picks the count so that samples land at most half a pixel apart.

    Args:
        hull: a ``Hull`` (B, X, Y, Z).
        rig: the V cameras.
        subsamples: samples per voxel axis (default: automatic, at most 12).

    Returns:
        (B, V, H, W) bool, (H, W) = ``rig.max_image_size``.
    """
    if not isinstance(hull, Hull):
        raise TypeError(f"hull: expected a Hull, got {type(hull).__name__}")
    occ = hull.occupied.to(rig.device)
    b, (h, w) = occ.shape[0], rig.max_image_size
    x = torch.nn.functional.pad(occ.to(torch.float32)[:, None], (1, 1, 1, 1, 1, 1))  # (B, 1, X+2, Y+2, Z+2)
    interior = -torch.nn.functional.max_pool3d(-x, 3, stride=1)[:, 0] > 0.5  # (B, X, Y, Z) all 27 occupied
    surface = (occ & ~interior).nonzero()  # (M, 4) frame, i, j, k (ragged: a picture helper)
    out = torch.zeros(b, rig.num_views, h, w, dtype=torch.bool, device=rig.device)
    if surface.shape[0] == 0:
        return out
    origin = hull.origin.to(device=rig.device, dtype=rig.dtype)
    centres = origin + (surface[:, 1:].to(rig.dtype) + 0.5) * hull.voxel_m  # (M, 3)
    if subsamples is None:
        depth = rig.project(centres)[1]  # (V, M)
        near = float(depth.masked_fill(depth <= hull.voxel_m, math.inf).amin().clamp_max(1e3))
        focal = float(rig.K[:, :2, :2].abs().amax())
        subsamples = min(12, max(1, math.ceil(2.0 * focal * hull.voxel_m / near)))
    s = (torch.arange(subsamples, device=rig.device, dtype=rig.dtype) + 0.5) / subsamples - 0.5
    offsets = torch.stack(torch.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3) * hull.voxel_m  # (k^3, 3)
    per = max(1, _CHUNK_POINTS // offsets.shape[0])
    for i in range(0, centres.shape[0], per):  # memory chunks
        pts = (centres[i:i + per, None] + offsets).reshape(-1, 3)  # (m*k^3, 3)
        frame = surface[i:i + per, 0].repeat_interleave(offsets.shape[0])
        idx, ok = _pixel_index(pts, rig)  # (m*k^3, V)
        flat = (frame[:, None] * rig.num_views + torch.arange(rig.num_views, device=rig.device)) * (h * w) + idx
        out.view(-1)[flat[ok]] = True
    return out


# ---------------------------------------------------------------------- projection and lookup
def _pixel_index(points: Tensor, rig: CameraRig) -> tuple[Tensor, Tensor]:
    """Nearest-pixel index ``row * W + col`` (W = padded width) of points in every view, and validity.

    The same model as ``CameraRig.project`` (OpenCV distortion, validity: in front, inside the monotonic
    radius, inside the camera's own image), written out for speed: one matmul for all views, then the
    distortion polynomial in place.

    Args:
        points: (M, 3) world frame, rig dtype.

    Returns:
        (M, V) int64 indices (0 where not valid) and (M, V) bool.
    """
    h, w = rig.max_image_size
    xc = torch.addmm(rig.t.reshape(1, -1), points, rig.R.permute(2, 0, 1).reshape(3, -1))  # (M, V*3)
    xc = xc.view(-1, rig.num_views, 3)  # (M, V, 3)
    z = xc[..., 2]
    iz = z.reciprocal()
    x, y = xc[..., 0] * iz, xc[..., 1] * iz  # (M, V) normalised
    r2 = x * x + y * y
    xd, yd = _distort(x, y, r2, rig.dist)
    u = torch.addcmul(rig.K[:, 0, 2], xd, rig.K[:, 0, 0])  # (M, V) pixels
    v = torch.addcmul(rig.K[:, 1, 2], yd, rig.K[:, 1, 1])
    col, row = (u + 0.5).floor_(), (v + 0.5).floor_()
    size = rig.image_size.to(u.dtype)
    ok = (z > _MIN_DEPTH_M) & (r2 <= rig.valid_radius.square()) & (col >= 0) & (row >= 0)
    ok &= (col < size[:, 1]) & (row < size[:, 0])
    idx = torch.where(ok, row.long() * w + col.long(), 0)
    return idx, ok


def _distort(x: Tensor, y: Tensor, r2: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV's distortion of normalised (M, V) coordinates with (V, P) coefficients, P in {5, 8, 12}."""
    k1, k2, p1, p2, k3 = dist[:, :5].unbind(-1)
    radial = torch.addcmul(k2, k3, r2).mul_(r2).add_(k1).mul_(r2).add_(1.0)  # 1 + k1 r2 + k2 r4 + k3 r6
    if dist.shape[1] >= 8:
        k4, k5, k6 = dist[:, 5:8].unbind(-1)
        radial = radial / torch.addcmul(k5, k6, r2).mul_(r2).add_(k4).mul_(r2).add_(1.0)
    xy2 = 2 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * radial + p2 * xy2 + p1 * (r2 + 2 * y * y)
    if dist.shape[1] >= 12:
        s1, s2, s3, s4 = dist[:, 8:12].unbind(-1)
        r4 = r2 * r2
        xd, yd = xd + s1 * r2 + s2 * r4, yd + s3 * r2 + s4 * r4
    return xd, yd


def _consistent(points: Tensor, candidate: Tensor, masks: Tensor, rig: CameraRig) -> Tensor:
    """(B, N) bool: ``candidate`` and foreground in every view of its own frame; points (B, N, 3)."""
    b, n = candidate.shape
    out = torch.zeros_like(candidate)
    if points.device.type == "cpu":  # compact: project only the candidates (a host sync, cheap on CPU)
        sel = candidate.flatten().nonzero()[:, 0]  # (M,)
        frame, flat_pts = sel // n, points.reshape(-1, 3)[sel]
        out.view(-1)[sel] = _lookup(flat_pts, frame, masks, rig)
        return out
    frame = torch.arange(b, device=points.device).repeat_interleave(n)
    return candidate & _lookup(points.reshape(-1, 3), frame, masks, rig).reshape(b, n)


def _lookup(points: Tensor, frame: Tensor, masks: Tensor, rig: CameraRig) -> Tensor:
    """(M,) bool: point m is foreground in every view of frame ``frame[m]``; in chunks."""
    v, h, w = masks.shape[1:]
    flat = masks.reshape(-1)
    views = torch.arange(v, device=points.device) * (h * w)
    out = []
    for s in range(0, points.shape[0], _CHUNK_POINTS):  # memory chunks
        idx, ok = _pixel_index(points[s:s + _CHUNK_POINTS], rig)  # (m, V)
        base = frame[s:s + _CHUNK_POINTS, None] * (v * h * w) + views
        out.append((flat[base + idx] & ok).all(-1))
    return torch.cat(out) if out else torch.zeros(0, dtype=torch.bool, device=points.device)


def _consistent_shared(points: Tensor, masks: Tensor, rig: CameraRig) -> Tensor:
    """(B, N) bool: the same (N, 3) points tested against the masks of every frame (projected once)."""
    b, v, h, w = masks.shape
    flat = masks.reshape(b, -1)  # (B, V*H*W)
    views = torch.arange(v, device=points.device) * (h * w)
    out = []
    for s in range(0, points.shape[0], _CHUNK_POINTS):  # memory chunks
        idx, ok = _pixel_index(points[s:s + _CHUNK_POINTS], rig)  # (m, V)
        fg = flat[:, (idx + views).flatten()].reshape(b, -1, v)  # (B, m, V)
        out.append((fg & ok).all(-1))
    return torch.cat(out, 1)


# ---------------------------------------------------------------------- validation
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


def _check_positive(value: float, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name}: expected a positive length in metres, got {value!r}")
