"""The paper's ray-search sampler: random foreground pixels, their rays clipped to each limb's box, fixed steps
from the segment midpoint outwards, kept where foreground in every view.

References:
    Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models, 2004
    (section 5: random foreground pixel -> ray -> box segment -> fixed steps from the midpoint outwards).
"""

from __future__ import annotations

import torch
from torch import Tensor

from limbtorch.cameras import CameraRig
from limbtorch.carving._common import _Draws, _padded
from limbtorch.carving._cull import _box_interval, _silhouette_boxes
from limbtorch.carving._walk import (
    _Batch,
    _chunk_steps,
    _groups,
    _kept,
    _step_range,
    _walk_batch,
    _walk_constants,
    _walk_group,
)
from limbtorch.carving.box import _ray_box
from limbtorch.carving.table import RayTable


def _ray_search(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float, n_steps: int,
                draws: _Draws, table: RayTable | None, min_views: int | None = None, step_budget: int | None = None,
                batched: bool | None = None) -> tuple[Tensor, Tensor]:
    """The ray sampler's valid candidates, compact (what ``sample_candidates`` pads).

    Draws the rays of every frame and limb and clips them to the limb boxes; steps are counted from each
    segment's midpoint (step s is offset k = 0, +1, -1, +2, ... times ``step_m``, s < S = ``n_steps``). With
    a ray table each segment is first cut to the part that projects into every other view's silhouette box
    (``_silhouette_boxes``, ``_box_interval``: only steps that would fail are left out, see
    ``lens.pixel_margin``).
    Only the steps left on each segment are made (``_step_range``), in chunks (``_groups``) of all rays
    (``_walk_batch``) or of rays of one frame and one source view (``_walk_group``, see ``batched``). With
    ``min_views`` < V a step is kept where it is foreground in at least that many views (its own view counts: a
    point on a foreground pixel's ray projects onto it), and segments are cut to the part inside at least that
    many views' silhouette boxes.
    With ``step_budget`` each frame's limb walks its rays in the order drawn until their steps reach the budget
    (the first ray that reaches it still walks whole): a uniform random subset of its rays, so a limb with
    long segments inside the silhouettes (the arms' wide regions) tests no more steps than it needs.

    Args:
        boxes: (B, L, 2, 3) every frame's limb boxes (``sample_candidates`` expands shared ones).
        step_budget: the steps a frame's limb tests at most (give or take its last ray); None: every ray walks.
        batched: walk the every-view test's rays of all frames and cameras at once (``_walk_batch``: each step
            tested in the V views, a number of tensor operations and host syncs that does not grow with frames and
            cameras) rather than by (frame, camera) group (``_walk_group``: V - 1 views, the survivors of the first
            only in the rest, faster on the CPU); the same steps. Default: batched off the CPU. The k-of-V test
            (``min_views`` < V) always walks batched (it counts every view on every step either way); one camera
            by groups (nothing to test).

    Returns:
        index (M,) int64 flat indices into (B * L, R * S), in no particular order, and points (M, 3), metres.
    """
    b, v, h, w = masks.shape
    n_limbs = boxes.shape[1]  # boxes: (B, L, 2, 3)
    u = draws.uniform((2, b, n_limbs, n_rays), 1, rig.device)  # (view, pixel) uniforms of every ray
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
    t_near, t_far, hit = _ray_box(origins, dirs, boxes[:, :, None])  # (B, L, R); NaN directions (not ok) miss
    depth = (rig.R[:, 2].index_select(0, own).reshape(dirs.shape) * dirs).sum(-1)  # (B, L, R) own depth per unit t
    frame = torch.arange(b, device=rig.device).repeat_interleave(n_limbs * n_rays)  # (B*L*R,)
    lo, hi = t_near, t_far
    k_of_v = min_views is not None and min_views < v
    boxes_2d = _silhouette_boxes(masks, rig, table, fg, counts) if table is not None else None
    if boxes_2d is not None:  # only the part of each segment that projects into every view's silhouette box
        cull_lo, cull_hi = _box_interval(rig, view.reshape(b, -1), dirs.reshape(b, -1, 3), boxes_2d,
                                         min_views - 1 if k_of_v else None)
        lo, hi = torch.maximum(lo, cull_lo.view_as(lo)), torch.minimum(hi, cull_hi.view_as(hi))
    mid, first, count = _step_range(t_near, t_far, lo, hi, depth, step_m, n_steps)
    count = torch.where(ok & hit & (depth > 0), count.clamp_min(0), 0).long()  # (B, L, R) steps per ray
    if step_budget is not None:  # the rays drawn before this one already walk the budget: it stays put
        count = torch.where(count.cumsum(-1) - count < step_budget, count, 0)
    count = count.flatten()  # (B*L*R,)
    # Per ray, as rows (one gather per chunk): mid, first k, step count, direction.
    per_ray = torch.cat([torch.stack([mid, first, count.view_as(mid).to(mid.dtype)]),
                         dirs.permute(3, 0, 1, 2)]).reshape(6, -1)  # (6, B*L*R)
    padded = _padded(masks).flatten(2)  # (B, V, (H+2)*(W+2))
    walk = table.walk if table is not None else _walk_constants(rig)
    per_ray_test = per_ray.to(walk.centres.dtype)  # a float64 rig's steps are tested in float32 (``_walk._test_dtype``)
    if batched is None:
        batched = rig.device.type != "cpu"
    if (batched and v > 1) or k_of_v:  # one walk of every frame and camera, V views tested per step
        batch, need = _Batch(own, frame, walk.every, walk.centres), min_views - 1 if k_of_v else v - 1
        found = [_walk_batch(per_ray_test, chunks, batch, padded, step_m, need) for _, _, chunks in
                 _groups(count, torch.zeros_like(count), 1, _chunk_steps(rig.device, v))]
    else:
        found = [_walk_group(per_ray_test, chunks, cam, padded[f], step_m, walk)
                 for f, cam, chunks in _groups(count, frame * v + own, v)]
    if not found:
        return torch.zeros(0, dtype=torch.int64, device=rig.device), dirs.new_zeros(0, 3)
    ray, col = (x[0] if len(x) == 1 else torch.cat(x) for x in zip(*found, strict=True))  # every kept step
    step, points = _kept(per_ray, ray, col, rig.centers.t().index_select(1, own.index_select(0, ray)), step_m)
    return ray * n_steps + step, points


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
