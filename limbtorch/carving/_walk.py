"""The ray sampler's inner loop: per-ray step ranges, chunks of rays, and the tests of their steps against the
other views (``carving.rays._ray_search`` drives it).

A step passes a view when its point, a + t b in that camera's frame, is valid there (``CameraRig.project``'s
validity) and rounds to a foreground pixel of the view's padded mask. Steps are tested in camera coordinates on
dense (steps, rays) blocks, by one of two walks that keep the same steps: by (frame, source camera) group
(``_walk_group``: the every-view test on the CPU, a view at a time, the first on every step and the rest on its
survivors) or batched (``_walk_batch``: the rays of all frames and cameras in the same chunks, every view on
every step, counted; the k-of-V test, and every test off the CPU, where launches and host syncs must not grow
with frames and cameras). A float64 rig's steps are tested in float32 (``_test_dtype``: the default search of one
frame 48 -> 42 ms; the two can disagree only within float32 rounding of a pixel's edge, the smallest depth or the
lens's fold: ``CameraRig.project``'s validity and pixel, to that rounding); the walks return each kept step as
(ray, step column), and ``_kept`` makes its world point in the rig's dtype, the point a float64 walk makes. Each
view's constants are 0-dim, (n, 1) or per-ray (n, Rc) tensors of the test dtype (a Python float operand costs a
conversion per operation). Eager CPU costs shaped this code: per-ray operands broadcast along long rows (rays),
not short ones (steps); invalid points are sent off the image by an offset instead of a bool mask (float
comparisons cost ~3x an arithmetic pass); in-place operations where the operands allow.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import Tensor

from limbtorch.cameras import MIN_DEPTH_M, CameraRig
from limbtorch.lens import distort_terms

_CHUNK_RAY_POINTS = 1 << 17  # ray steps per chunk of the ray sampler on the CPU (bounds the memory)
_ACCELERATOR_RAY_POINTS = 1 << 22  # and elsewhere (fewer launches and host syncs)
_BATCH_VIEWS = 3  # views per step that the batched walk's chunks are sized for (``_chunk_steps``)
_INVALID_PX = 1e38  # pixel offset per unit by which a depth or r2 is out of range (>= an ulp: >= 1e16 px)
_R2_CAP = 1e8  # r2 fed to the distortion polynomial is capped (points ~90 degrees off axis) so it stays finite


def _step_range(t_near: Tensor, t_far: Tensor, lo: Tensor, hi: Tensor, depth: Tensor, step_m: float, n_steps: int
                ) -> tuple[Tensor, Tensor, Tensor]:
    """Per ray, the steps to make: the midpoint ``mid`` of its segment [t_near, t_far] and the offsets
    k = first, ..., first + count - 1 whose points t = k * step_m + mid (computed so, as ``_first_view``
    does) lie in [lo, hi] (within the segment), in front of the own camera (t * depth > the minimum depth;
    depth > 0 assumed) and within the S steps (s = 2k - 1 for k > 0, -2k for k <= 0, s < S).

    Returns mid, first and count (float, integer-valued; count may be negative), each shaped like t_near.
    """
    mid = 0.5 * (t_near + t_far)
    first = ((torch.maximum(lo, MIN_DEPTH_M / depth) - mid) / step_m).ceil() - 1  # at most a step off
    last = ((hi - mid) / step_m).floor() + 1
    for _ in range(2):
        t = first * step_m + mid
        first = first + ((t < lo) | (t * depth <= MIN_DEPTH_M)).to(mid.dtype)
        last = last - (last * step_m + mid > hi).to(mid.dtype)
    first = first.clamp_min(-((n_steps - 1) // 2))
    return mid, first, last.clamp_max(n_steps // 2) - first + 1


def _groups(count: Tensor, group: Tensor, n_views: int, steps_per_chunk: int | None = None
            ) -> Iterator[tuple[int, int, list[tuple[Tensor, int, bool]]]]:
    """Rays by frame and source view (``group`` (R,) = frame * V + view), each group's sorted by step count
    ``count`` (R,), longest first, and cut in chunks: each of at most ``steps_per_chunk`` steps (default
    ``_chunk_steps``) or one ray, all its rays at least half as long as its first, which sets its width, unless
    that would leave it (or the rest of the group) under an eighth of that size (every chunk costs some 40 tensor
    operations). Yields (frame, view, chunks) with chunks [(rays (Rc,), Sc the longest's count, whether the
    counts differ)]; rays of no steps are left out."""
    longest, top = torch.stack([count.max(), group.max()]).tolist() if count.numel() else (0, 0)  # one read-back
    key = group * (longest + 1) + (longest - count)  # (R,) by group, longest first in each
    order = _argsort_small(key, top * (longest + 1) + longest + 1 if count.numel() else 1)
    host = torch.stack([count, group]).index_select(1, order).cpu().numpy()  # one more (tolist costs ~0.2 ms)
    neg, sizes = -host[0], np.bincount(host[1]).tolist()  # steps, ascending within each group; rays per group
    per = _chunk_steps(count.device) if steps_per_chunk is None else steps_per_chunk
    end = 0
    for g, size in enumerate(sizes):
        start, end, chunks = end, end + size, []
        stop = start + int(np.searchsorted(neg[start:end], 0))  # rays [start, stop) have steps
        while start < stop:
            width = int(-neg[start])
            most = start + max(1, per // width)
            cut = start + int(np.searchsorted(neg[start:stop], -0.5 * width, side="right"))  # count < width / 2
            if (cut - start) * width < per // 8:
                cut = start + max(1, per // 8 // width)
            cut = min(cut, most, stop)
            if cut < stop and (stop - cut) * width <= per // 8:  # a short tail costs less than another chunk
                cut = min(stop, most)
            chunks.append((order[start:cut], width, bool(neg[cut - 1] != -width)))
            start = cut
        if chunks:
            yield g // n_views, g % n_views, chunks


def _chunk_steps(device: torch.device, n_views: int | None = None) -> int:
    """Ray steps per chunk: on the CPU ``_CHUNK_RAY_POINTS`` (bounds the memory), elsewhere
    ``_ACCELERATOR_RAY_POINTS`` (fewer launches and host syncs). That is for the grouped walk, whose steps meet the
    first other view at once (and the rest only as survivors); the batched walk's steps each meet all ``n_views``
    views at once, so its chunks hold ``_BATCH_VIEWS`` / ``n_views`` of that many steps: the (step, view) tests of
    a grouped k-of-V chunk at the usual four cameras (0.4 M on the CPU, 12.6 M elsewhere, whatever the cameras)."""
    steps = _CHUNK_RAY_POINTS if device.type == "cpu" else _ACCELERATOR_RAY_POINTS
    return steps if n_views is None else max(1, steps * _BATCH_VIEWS // n_views)


def _argsort_small(key: Tensor, bound: int) -> Tensor:
    """A stable argsort of (R,) int64 keys in [0, bound): as int16 (or int32) keys, padded to 2^15 keys with
    ``bound`` (torch's CPU sort takes a radix sort for that many small integers: 4x faster than int64 keys
    of 20,000 rays, which it sorts by comparison)."""
    small = torch.int16 if bound < 2 ** 15 else torch.int32 if bound < 2 ** 31 else torch.int64
    n = key.numel()
    if key.device.type == "cpu" and n < 2 ** 15:
        key = torch.cat([key, key.new_full((2 ** 15 - n,), bound)])
    return key.to(small).argsort(stable=True)[:n]


def _walk_group(per_ray: Tensor, chunks: list[tuple[Tensor, int, bool]], own: int, flat: Tensor, step_m: float,
                walk: _Walk) -> tuple[Tensor, Tensor]:
    """The steps of one frame's rays from camera ``own`` that are foreground in every other view.

    The first other view (``_Walk.first``) tests each chunk's steps at once (``_first_view``); the remaining
    views test its survivors, all chunks and views in one pass. The own view is not tested: a point on the ray of a
    foreground pixel, in front of that camera, projects back onto that pixel (the ray table's rays reproject
    within 0.01 px). Points are tested in each camera's frame as a + t b, a the own camera's centre there and
    b the direction, without forming world points first.

    Args:
        per_ray: (6, R) mid, first k, step count (see ``_step_range``) and direction (3 rows) of every ray, in the
            test dtype (``_test_dtype``, that of ``walk``).
        chunks: from ``_groups``.
        own: the rays' camera.
        flat: (V, (H+2)*(W+2)) the frame's padded masks, flattened.

    Returns:
        ray (M,) int64 index into R and col (M,) offset from its first k (float, exact integers): ``_kept``'s input.
    """
    rest = walk.rest[own]
    found = [_first_view(per_ray, rays, width, ragged, walk.first[own], flat, step_m)
             for rays, width, ragged in chunks]
    # (m,) each: ray, offset from its first k, t
    ray, col, t = (x[0] if len(x) == 1 else torch.cat(x) for x in zip(*found, strict=True))
    if rest is not None:  # foreground in the other views at once (few fail there: no compaction in between)
        d = per_ray[3:].index_select(1, ray)  # (3, m)
        keep = functools.reduce(torch.logical_and, _on_foreground(t, (rest.rotation @ d).transpose(0, 1), rest,
                                                                 flat).unbind(0))  # (m,); .all(0) is slower
        sel = keep.nonzero()[:, 0]
        ray, col = ray.index_select(0, sel), col.index_select(0, sel)
    return ray, col


def _walk_batch(per_ray: Tensor, chunks: list[tuple[Tensor, int, bool]], batch: _Batch, padded: Tensor,
                step_m: float, need: int) -> tuple[Tensor, Tensor]:
    """The steps of the rays of every frame and camera at once that are foreground in at least ``need`` of the
    views other than their own (V - 1: every other view, ``_walk_group``'s steps): each step tested in all V views
    (``_count_views``, its own view skipped), in a fixed number of tensor operations per chunk whatever the frames
    and cameras, so that launches and host syncs do not grow with them.

    Args:
        per_ray: (6, R) as in ``_walk_group``; chunks: from ``_groups`` of all rays as one group.
        batch: the rays' cameras and frames and the views' constants.
        padded: (B, V, (H+2)*(W+2)) the frames' padded masks, flattened.

    Returns:
        ray (M,) int64 index into R and col (M,) as in ``_walk_group``.
    """
    found = [_first_view(per_ray, rays, width, ragged, None, padded, step_m, batch=batch, need=need)[:2]
             for rays, width, ragged in chunks]
    ray, col = (x[0] if len(x) == 1 else torch.cat(x) for x in zip(*found, strict=True))
    return ray, col


def _kept(per_ray: Tensor, ray: Tensor, col: Tensor, origin: Tensor, step_m: float) -> tuple[Tensor, Tensor]:
    """The walks' kept steps (``ray`` (M,) index into R, ``col`` (M,) offset from its first k) as step s (M,) int64
    (s = 2k - 1 for k > 0, -2k for k <= 0) and world points (M, 3), metres: t = k ``step_m`` + mid along the ray's
    direction from ``origin`` (3, M), each ray's camera centre, in the dtype of ``per_ray`` (6, R) (the rig's: the
    same points as a walk tested in that dtype would make, ``_first_view``'s t)."""
    k = per_ray[1].index_select(0, ray).add_(col.to(per_ray.dtype))  # (M,) float, exact integers
    t = k.mul(step_m).add_(per_ray[0].index_select(0, ray))
    step = k.mul_(2).sub_(0.5).abs_().sub_(0.5).long()
    return step, torch.addcmul(origin, t[None], per_ray[3:].index_select(1, ray)).t()


def _first_view(per_ray: Tensor, rays: Tensor, width: int, ragged: bool, view: _ViewSet | None, flat: Tensor,
                step_m: float, *, batch: _Batch | None = None, need: int = 0) -> tuple[Tensor, Tensor, Tensor]:
    """The Rc x Sc steps of a chunk of ``rays`` (Rc,) foreground in ``view`` (the first other view of their
    camera, or None: all steps), less the steps past each ray's end when ``ragged`` (the counts differ).
    Returns ray (m,) int64 index into R, col (m,) offset from its first k (float, exact integers), t (m,),
    ray by ray.

    With ``batch`` (``view`` unused) the rays come from any frame and camera, and a step is kept where at least
    ``need`` of the views other than its ray's own are foreground (``_count_views``). The steps are laid out
    (Sc, Rc): the per-ray operands broadcast along rows of Rc (Sc is short)."""
    chunk = per_ray.index_select(1, rays)  # (6, Rc)
    mid, first, count = chunk[:3, None]  # (1, Rc) each
    k = torch.arange(width, device=chunk.device, dtype=chunk.dtype)[:, None] + first  # (Sc, Rc)
    past = (k - (first + count - 1)).clamp_min_(0) if ragged else None  # > 0 for steps past the ray's end
    t = k.mul_(step_m).add_(mid)  # as in _step_range
    if batch is not None:
        views, own = batch.of(rays)
        keep = _count_views(t, chunk[3:], views, flat, past, need, own)  # (Sc, Rc)
    elif view is not None:
        keep = _on_foreground(t, (view.rotation[0] @ chunk[3:])[:, None], view, flat, past)  # (Sc, Rc)
    else:
        keep = past == 0 if past is not None else torch.ones_like(t, dtype=torch.bool)
    row, col = keep.t().nonzero().unbind(1)  # (m,) each: ray in the chunk, step column; ray by ray
    return rays.index_select(0, row), col.to(t.dtype), t.view(-1).index_select(0, col * len(rays) + row)


def _on_foreground(t: Tensor, b: Tensor, views: _ViewSet, masks: Tensor, fail: Tensor | None = None) -> Tensor:
    """Whether the points a + t b in the frames of n cameras (a = ``views.centre``, b (3, ...) directions
    there, broadcasting against t and the views' constants) are valid there (``CameraRig.project``'s
    validity) and round to foreground pixels of the padded masks: one frame's (V, (H+2)*(W+2)), or with a batch's
    views (``_Batch.of``) all frames' (B, V, (H+2)*(W+2)); ``fail`` (>= 0, of the broadcast shape) fails the points
    where it is positive. Returns bool of the broadcast shape."""
    flat = masks[views.views[0]] if len(views.views) == 1 else masks.view(-1)  # one view's, or all the stack's
    idx = _pixel_index(t, b, views, fail, wide=flat.numel() >= 2 ** 31)
    return flat.index_select(0, idx.view(-1)).view_as(idx)


def _count_views(t: Tensor, dirs: Tensor, views: _ViewSet, masks: Tensor, past: Tensor | None, need: int,
                 skip: Tensor) -> Tensor:
    """(Sc, Rc) bool: the steps t (Sc, Rc) along directions (3, Rc) foreground in at least ``need`` of the n
    ``views`` that count for their ray (``skip`` (n, Rc) > 0: it does not) and not past their ray's end."""
    b = (views.rotation @ dirs).transpose(0, 1)  # (3, n, Rc): broadcast against the steps (Sc, 1, Rc), not copied
    fg = _on_foreground(t[:, None], b, views, masks, skip if past is None else past[:, None] + skip)  # (Sc, n, Rc)
    keep = fg.view(torch.uint8).sum(1, dtype=torch.uint8 if b.shape[1] < 256 else torch.int32) >= need  # (Sc, Rc)
    if past is not None:  # need = 0 keeps every step: those past the ray's end must still go
        keep &= past == 0
    return keep


def _pixel_index(t: Tensor, b: Tensor, views: _ViewSet, fail: Tensor | None = None, *, wide: bool = False
                 ) -> Tensor:
    """The carving's projection: where the points a + t b (as in ``_on_foreground``) round to in padded masks.

    Returns the flat index of the nearest pixel, ``floor(u + 0.5) + 1`` and ``floor(v + 0.5) + 1``, into one
    view's padded mask ((H+2)*(W+2)) when ``views`` holds one view, else into the stacked padded masks (the view's
    rows offset by ``views.row_offset``: V*(H+2)*(W+2) of one frame, B*V*(H+2)*(W+2) of a batch's). Points that
    are not valid (behind the camera, beyond the fold, or ``fail`` > 0) land on the ring of background around the
    mask, as do points outside the image. int32 (int64 when ``wide``), of the broadcast shape.
    """
    col, row, _, _, off = _project_views(t, b, views, fail)
    col = col.add_(off, alpha=_INVALID_PX).clamp_(0, views.wp - 1).to(torch.int32)
    row = row.clamp_(0, views.hp - 1).to(torch.int32)
    if len(views.views) > 1:
        row.add_(views.row_offset)
    if not wide:
        return row.mul_(views.wp).add_(col)
    return row.to(torch.int64).mul_(views.wp).add_(col)


def _project_views(t: Tensor, b: Tensor, views: _ViewSet, fail: Tensor | None = None, *, depth: bool = False
                   ) -> tuple[Tensor, Tensor, Tensor | None, Tensor, Tensor]:
    """The carving's one fast projection, of the points a + t b (as in ``_on_foreground``) into ``views``.

    Returns, each of the broadcast shape: u + 1.5 and v + 1.5 (pixels, so that truncation after clamping at 0
    is ``floor(u + 0.5) + 1``, the padded masks' index), with ``depth`` the depth z (clamped below at
    ``MIN_DEPTH_M``; else None: the ray walk reuses its memory), the
    squared undistorted normalised radius r2 (clamped above at ``_R2_CAP``) and ``off``, > 0 exactly where the
    point is not valid (z <= ``MIN_DEPTH_M``, r2 beyond the fold, or ``fail`` > 0).
    """
    a = views.centre
    z = (t * b[2]).add_(a[2])  # t b + a, rounded twice (not addcmul, which rounds once: other pixels at edges)
    # Invalid points (z <= MIN_DEPTH_M, r2 > radius2) are marked by off > 0, which sends them >= 1e16 px off the
    # image in _pixel_index (float compares are slow): depth_ok - z > 0 exactly when z < depth_ok, the smallest
    # valid depth; r2 - radius2 > 0 when r2 > radius2.
    off = torch.rsub(z, views.depth_ok).clamp_min_(0)
    if fail is not None:
        off.add_(fail)
    z = z.clamp_min_(MIN_DEPTH_M)
    iz = z.reciprocal() if depth else z.reciprocal_()
    x, y = (t * b[0]).add_(a[0]).mul_(iz), (t * b[1]).add_(a[1]).mul_(iz)
    r2 = (x * x).addcmul_(y, y)
    off.add_((r2 - views.radius2).clamp_min_(0))
    xd, yd = distort_terms(x, y, r2.clamp_max_(_R2_CAP), present=views.dist, coeffs=views.dist_t,
                            two_p1=views.two_p1, two_p2=views.two_p2, one=views.one)
    return xd.mul_(views.fx).add_(views.cx), yd.mul_(views.fy).add_(views.cy), z if depth else None, r2, off


@dataclass(frozen=True)
class _ViewSet:
    """Projection constants of n views, for points a + t b from one origin, as (n, 1) tensors of the rig's dtype
    (the walk's: ``_test_dtype``, ``to``) and device (a Python float operand costs a conversion per operation); in a
    batched walk's chunk (``_Batch.of``) ``centre`` and ``row_offset`` are per ray instead, (3, n, Rc) and (n, Rc).

    Attributes:
        views: the n views.
        centre: (3, n, 1) the origin (a source camera's centre, or the world origin) in each view's frame, metres.
        rotation: (n, 3, 3) the views' rotations (world to camera).
        fx, fy: focal lengths; cx, cy: principal points plus 1.5 (pixels: floor(u + 0.5) + 1 indexes the padded
            masks).
        radius2: squared valid radius; two_p1, two_p2: twice the tangential coefficients.
        row_offset: (n, 1) int32, the view's first row in the frame's stacked padded masks (a batch's: each ray's
            frame's view's first row in the stack of all frames).
        depth_ok: 0-dim, the smallest valid depth (the next value above MIN_DEPTH_M); one: 0-dim 1.
        dist: per coefficient, the largest magnitude over the views (0: the term is skipped); dist_t the
            coefficients, (n, 1) each.
        hp, wp: the padded mask size.
    """

    views: tuple[int, ...]
    centre: Tensor
    rotation: Tensor
    fx: Tensor
    fy: Tensor
    cx: Tensor
    cy: Tensor
    radius2: Tensor
    two_p1: Tensor
    two_p2: Tensor
    row_offset: Tensor
    depth_ok: Tensor
    one: Tensor
    dist: tuple[float, ...]
    dist_t: tuple[Tensor, ...]
    hp: int
    wp: int

    def to(self, dtype: torch.dtype) -> _ViewSet:
        """The same views' constants in ``dtype`` (``depth_ok`` the smallest valid depth there)."""
        if dtype == self.one.dtype:
            return self
        one = self.one.to(dtype)
        cast = {f: getattr(self, f).to(dtype) for f in ("centre", "rotation", "fx", "fy", "cx", "cy", "radius2",
                                                        "two_p1", "two_p2")}
        return replace(self, **cast, depth_ok=torch.nextafter(one * MIN_DEPTH_M, one), one=one,
                       dist_t=tuple(c.to(dtype) for c in self.dist_t))


@dataclass(frozen=True)
class _Walk:
    """The walk's per-source constants of a rig. The walk by groups (``_walk_group``): for rays from camera s,
    ``first[s]`` the other view tested on every step and ``rest[s]`` the remaining views (None for one or two
    cameras: nothing left). The other views come most nearly perpendicular first (the smallest |cos| between
    optical axes): a view facing the source (or facing away) rejects the fewest (the carving benchmark's rays from
    camera 2: 30 k survivors of camera 1's test, 53 k of camera 0's, which faces it). The batched walk
    (``_walk_batch``): ``every`` all V views (``_Batch.of`` gives each chunk its rays' origins) and ``centres``
    (V, 3, V) camera s's centre in each view's frame."""

    first: tuple[_ViewSet | None, ...]
    rest: tuple[_ViewSet | None, ...]
    every: _ViewSet
    centres: Tensor


@dataclass(frozen=True)
class _Batch:
    """The walk of all frames and cameras at once (``_walk_batch``): each ray's camera ``source`` (R,) and frame
    ``frame`` (R,), int64, and the rig's ``_Walk.every`` and ``_Walk.centres``."""

    source: Tensor
    frame: Tensor
    views: _ViewSet
    centres: Tensor

    def of(self, rays: Tensor) -> tuple[_ViewSet, Tensor]:
        """The V views' constants for a chunk of ``rays`` (Rc,) (each ray's own origin (3, V, Rc) and its frame's
        rows in the stacked padded masks (V, Rc)) and (V, Rc), 1 at each ray's own camera (not tested), else 0."""
        source = self.source.index_select(0, rays)  # (Rc,)
        n, hp = len(self.views.views), self.views.hp
        rows = self.views.row_offset + (self.frame.index_select(0, rays) * (n * hp)).to(torch.int32)  # (V, Rc)
        own = torch.arange(n, device=rays.device)[:, None] == source  # (V, Rc)
        return (replace(self.views, centre=self.centres.index_select(0, source).permute(1, 2, 0), row_offset=rows),
                own.to(self.centres.dtype))


def _test_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype the walk tests its steps in: float32 for a float64 rig (points still made in float64, ``_kept``)."""
    return torch.float32 if dtype == torch.float64 else dtype


def _walk_constants(rig: CameraRig) -> _Walk:
    """The ``_Walk`` of ``rig`` in ``_test_dtype`` (computed in the rig's dtype, then rounded: the camera-relative
    origins of a rig far from the world origin lose nothing to cancellation; read from the device once: a ray table
    holds it, see ``carving.ray_table``)."""
    cos = (rig.R[:, 2] @ rig.R[:, 2].t()).abs().tolist()  # (V, V)
    first, rest = [], []
    for s in range(rig.num_views):
        others = tuple(sorted((j for j in range(rig.num_views) if j != s), key=lambda j: (cos[s][j], j)))
        first.append(_view_set(rig, rig.centers[s], others[:1]) if others else None)
        rest.append(_view_set(rig, rig.centers[s], others[1:]) if len(others) > 1 else None)
    views = tuple(range(rig.num_views))
    every = torch.arange(rig.num_views, device=rig.device)
    centres = torch.stack([_origin_in(rig, rig.centers[s], every) for s in views])  # (V, 3, V, 1)
    dtype = _test_dtype(rig.dtype)
    return _Walk(tuple(None if f is None else f.to(dtype) for f in first),
                 tuple(None if r is None else r.to(dtype) for r in rest),
                 _view_set(rig, rig.centers.new_zeros(3), views).to(dtype), centres[..., 0].to(dtype))


def _origin_in(rig: CameraRig, origin: Tensor, sel: Tensor) -> Tensor:
    """(3, n, 1) the world point ``origin`` (3,) in the frames of the n cameras ``sel`` (n,), metres."""
    return (rig.R[sel] @ origin + rig.t[sel]).t()[..., None].contiguous()


def _view_set(rig: CameraRig, origin: Tensor, views: tuple[int, ...]) -> _ViewSet:
    """The constants of ``views`` for points a + t b from ``origin`` (3,), world frame (a camera's centre for
    its rays, the world origin for world points)."""
    h, w = rig.max_image_size
    sel = torch.tensor(views, device=rig.device)
    k, dist, rot = rig.K[sel], rig.dist[sel], rig.R[sel]  # (n, 3, 3), (n, P), (n, 3, 3)
    col = dict(device=rig.device, dtype=rig.dtype)
    one = torch.ones((), **col)
    return _ViewSet(
        views, _origin_in(rig, origin, sel), rot, k[:, 0, 0, None], k[:, 1, 1, None], k[:, 0, 2, None] + 1.5,
        k[:, 1, 2, None] + 1.5, rig.valid_radius[sel, None].square(), 2 * dist[:, 2:3], 2 * dist[:, 3:4],
        (sel[:, None] * (h + 2)).to(torch.int32), torch.nextafter(one * MIN_DEPTH_M, one), one,
        tuple(dist.abs().amax(0).tolist()), tuple(dist.t()[..., None].clone().unbind()), h + 2, w + 2)
