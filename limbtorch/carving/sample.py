"""Silhouette-consistent candidates for every frame and limb at once: the ray sampler (the paper's search) or
the hull sampler, and fixed-size random subsets of them (what scoring consumes)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_count, check_floating, check_positive, check_shape, check_tensor
from limbtorch.cameras import CameraRig
from limbtorch.carving._common import (
    _LENGTH,
    _check_boxes,
    _check_masks,
    _Draws,
    _min_views,
    _own_pixels,
    _steps_to_cover,
)
from limbtorch.carving.hull import _hull_candidates
from limbtorch.carving.rays import _ray_search
from limbtorch.carving.table import RayTable

__all__ = ["Candidates", "foreground_views", "pick_compact", "pick_valid", "sample_candidates"]

_MAX_PADDED_BYTES = 2 ** 31  # the padded (B, L, R * S) layout is refused beyond this, before it is allocated
_STEPS_PER_CANDIDATE = 10  # with max_candidates k, a frame's limb walks its rays until they test 10 k steps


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


def sample_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float,
                      generator: torch.Generator | int | Tensor, *, max_steps: int | None = None, sampler: str = "rays",
                      rays: RayTable | None = None, voxel_m: float | None = None,
                      max_candidates: int | None = None, min_views: int | None = None) -> Candidates:
    """Silhouette-consistent candidates for every frame and limb at once (the paper's carving search).

    ``sampler="rays"``: for every frame and limb draw ``n_rays`` (view uniform, then a foreground pixel of it
    uniform), back-project the pixel centres, clip each ray to that limb's box, step along the segment from
    its midpoint outwards (offsets 0, +1, -1, +2, ... times ``step_m``) and keep the points that are
    foreground in every view (or in ``min_views`` of them). ``sampler="hull"``: draw N of the voxel centres of
    the dense hull (``visual_hull`` at ``voxel_m``, default ``step_m``) that lie in the limb's box, uniformly without
    replacement (all of them, padded, when fewer). Both give N = n_rays * S, or with ``max_candidates`` a
    uniform random subset of at most that many valid candidates per frame and limb, N = ``max_candidates``
    (the detector's fixed scoring cost; the ray sampler then never forms the padded layout, and each frame's limb
    walks its rays, in the order drawn, only until they have tested 10 ``max_candidates`` steps: a limb whose
    rays run long inside the silhouettes needs fewer of them to find that many candidates).

    Args:
        masks: (B, V, H, W) bool silhouettes, (H, W) = ``rig.max_image_size``; pixels outside a camera's own
            image are ignored.
        rig: the V cameras (points are computed in its dtype).
        boxes: (L, 2, 3) limb boxes [min_xyz, max_xyz], metres, the same in every frame, or (B, L, 2, 3), each
            frame's own (a person-relative search: ``limbtorch.person.PersonSearch.boxes``).
        n_rays: R, rays per frame and limb.
        step_m: step along the rays, metres.
        generator: a ``torch.Generator`` (or an int seed for a CPU one; draws are made on its device), one stream
            for the batch; or (B,) int64 keys, one per frame (``frame_keys``): each frame's draws
            then come from its own counter-based stream, so its candidates do not depend on the other frames.
        max_steps: S, steps per ray; default ``1 + 2 * floor(d / (2 step_m))`` with d the longest box diagonal
            (every segment fits).
        sampler: "rays" or "hull".
        rays: a ``ray_table(rig)`` to look rays up instead of back-projecting (faster when reused).
        voxel_m: voxel side of the hull sampler (default ``step_m``).
        max_candidates: keep a random subset of at most this many valid candidates per frame and limb.
        min_views: keep the points foreground in at least this many views (default: all V, the paper; fewer
            tolerates a view whose silhouette misses part of the person). In [1, V].

    Returns:
        ``Candidates`` with points (B, L, N, 3) and valid (B, L, N) (with ``max_candidates`` the valid ones
        first); an empty silhouette, a box no ray crosses or a box behind the cameras gives no valid candidates.
    """
    dims = _check_masks(masks, rig)
    check_tensor(boxes, "boxes")
    check_shape(boxes, "L 2 3" if boxes.dim() == 3 else "B L 2 3", "boxes", dims)
    check_floating(boxes, "boxes")
    check_count(n_rays, "n_rays")
    check_positive(step_m, "step_m", _LENGTH)
    if sampler not in ("rays", "hull"):
        raise ValueError(f"sampler: expected 'rays' or 'hull', got {sampler!r}")
    boxes = boxes.to(device=rig.device, dtype=rig.dtype)
    diagonal, _ = _check_boxes(boxes)
    boxes = boxes.expand(dims["B"], *boxes.shape[-3:]) if boxes.dim() == 3 else boxes  # (B, L, 2, 3)
    if max_steps is None:
        max_steps = _steps_to_cover(diagonal, step_m)
    else:
        check_count(max_steps, "max_steps")
    n_limbs = boxes.shape[1]
    n_padded = dims["B"] * n_limbs * n_rays * max_steps
    padded_bytes = n_padded * (3 * rig.K.element_size() + 1)  # the padded layout's points and valid flags
    if n_padded >= 2 ** 31 or (max_candidates is None and padded_bytes > _MAX_PADDED_BYTES):
        raise ValueError(f"step_m: {step_m} m makes S = {max_steps} steps per ray over boxes up to "
                         f"{diagonal:.1f} m across, B x L x n_rays x S = {n_padded} padded candidates "
                         f"({padded_bytes / 2 ** 30:.1f} GiB; at most 2^31 and {_MAX_PADDED_BYTES / 2 ** 30:.0f} GiB): "
                         "boxes that large suggest millimetres or centimetres read as metres; otherwise pass a larger "
                         "step_m, fewer n_rays, a max_steps or max_candidates")
    if max_candidates is not None:
        check_count(max_candidates, "max_candidates")
    need = _min_views(min_views, rig)
    draws = _Draws(generator, dims["B"])
    if rays is not None and not isinstance(rays, RayTable):
        raise TypeError(f"rays: expected a RayTable (ray_table(rig)) or None, got {type(rays).__name__}")
    if n_padded == 0:  # no frames or no limbs
        n = n_rays * max_steps if max_candidates is None else max_candidates
        return Candidates(torch.zeros(dims["B"], n_limbs, n, 3, dtype=rig.dtype, device=rig.device),
                          torch.zeros(dims["B"], n_limbs, n, dtype=torch.bool, device=rig.device))
    masks = _own_pixels(masks, rig)
    if sampler == "hull":
        vox = step_m if voxel_m is None else voxel_m
        check_positive(vox, "voxel_m", _LENGTH)
        points, valid = _hull_candidates(masks, rig, boxes, n_rays * max_steps, vox, draws, need)
        if max_candidates is None:
            return Candidates(points, valid)
        keys = draws.uniform(tuple(valid.shape), 0, valid.device, stream=1)
        points, valid = pick_valid(points, valid, max_candidates, keys=keys)  # (B, L, min(k, N), ...)
        pad = max_candidates - valid.shape[-1]
        return Candidates(torch.nn.functional.pad(points, (0, 0, 0, pad)), torch.nn.functional.pad(valid, (0, pad)))
    if rays is not None and not rays.matches(rig):
        raise ValueError(f"rays: expected a ray table of this rig ({rig}, on {rig.device}), got one of {rays.rig} on "
                         f"{rays.rig.device}; build it with ray_table(rig)")
    if max_candidates is None:
        return _ray_candidates(masks, rig, boxes, n_rays, step_m, max_steps, draws, rays, need)
    index, found = _ray_search(masks, rig, boxes, n_rays, step_m, max_steps, draws, rays, need,
                               step_budget=_STEPS_PER_CANDIDATE * max_candidates)
    b, per_frame = dims["B"], n_limbs * n_rays * max_steps
    group = torch.div(index, n_rays * max_steps, rounding_mode="floor")  # frame * L + limb of each candidate
    frame = torch.div(index, per_frame, rounding_mode="floor")
    keys = draws.bits(frame, index - frame * per_frame, 40, stream=1)  # named within the frame
    return Candidates(*pick_compact(group, found, b * n_limbs, max_candidates, keys=keys, shape=(b, n_limbs)))


def _ray_candidates(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float, n_steps: int,
                    draws: _Draws, table: RayTable | None, min_views: int) -> Candidates:
    """The ray sampler in the padded (B, L, R * S) layout of ``Candidates``."""
    b, n_limbs = masks.shape[0], boxes.shape[1]
    index, found = _ray_search(masks, rig, boxes, n_rays, step_m, n_steps, draws, table, min_views)
    points = torch.zeros(b * n_limbs * n_rays * n_steps, 3, dtype=rig.dtype, device=rig.device)
    valid = torch.zeros(b * n_limbs * n_rays * n_steps, dtype=torch.bool, device=rig.device)
    points.index_copy_(0, index, found)
    valid.index_fill_(0, index, True)
    return Candidates(points.reshape(b, n_limbs, -1, 3), valid.reshape(b, n_limbs, -1))


def pick_valid(points: Tensor, valid: Tensor, k: int, generator: torch.Generator | None = None, *,
               keys: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """A uniform random subset of at most ``k`` valid candidates per frame and limb, as fixed-size tensors.

    Args:
        points: (B, L, N, 3) candidates; valid: (B, L, N) bool.
        k: subset size (min(k, N) kept).
        generator: source of the random keys (drawn on its device, then moved to the points').
        keys: (B, L, N) random keys in [0, 1) to use instead (one of the two).

    Returns:
        points (B, L, k', 3) and valid (B, L, k'): the valid ones first, k' = min(k, N).
    """
    if keys is None:
        keys = torch.rand(valid.shape, generator=generator, device=generator.device)  # type: ignore[union-attr]
    keys = keys.to(valid.device).masked_fill(~valid, -1.0)
    top, idx = keys.topk(min(k, keys.shape[-1]), dim=-1)  # (B, L, k')
    return torch.gather(points, 2, idx[..., None].expand(-1, -1, -1, 3)), top >= 0


def pick_compact(group: Tensor, points: Tensor, n_groups: int, k: int, generator: torch.Generator | None = None, *,
                 shape: tuple[int, ...] | None = None, keys: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """``pick_valid`` for candidates given as a list: a uniform random subset of at most ``k`` points per group.

    Args:
        group: (M,) int64 group of each point, in [0, n_groups); points: (M, 3).
        n_groups: G; k: subset size per group.
        generator: source of the random keys (drawn on its device, then moved to the points').
        shape: optional shape to give the G groups (e.g. (B, L)).
        keys: (M,) int64 random keys in [0, 2^40) to use instead of the generator's.

    Returns:
        points (*shape, k, 3) and valid (*shape, k), the valid ones first.
    """
    if keys is None:
        keys = torch.randint(0, 1 << 40, group.shape, generator=generator,
                             device=generator.device)  # type: ignore[union-attr]
    order = (group * (1 << 40) + keys.to(group.device)).argsort(stable=True)  # by group, at random within each
    group = group.index_select(0, order)
    counts = torch.zeros(n_groups, dtype=group.dtype, device=group.device).index_add_(0, group, torch.ones_like(group))
    rank = torch.arange(group.numel(), device=group.device) - (counts.cumsum(0) - counts).index_select(0, group)
    kept = (rank < k).nonzero()[:, 0]  # the one read-back (bincount, and five boolean masks, would each add one)
    slot = group.index_select(0, kept) * k + rank.index_select(0, kept)  # (m,) into the flat (G * k) output
    out = points.new_zeros(n_groups * k, 3).index_copy_(0, slot, points.index_select(0, order.index_select(0, kept)))
    valid = torch.zeros(n_groups * k, dtype=torch.bool, device=points.device).index_fill_(0, slot, True)
    shape = (n_groups,) if shape is None else shape
    return out.reshape(*shape, k, 3), valid.reshape(*shape, k)


def foreground_views(masks: Tensor, rig: CameraRig, points: Tensor) -> Tensor:
    """Which views see each point on their silhouette: valid (``CameraRig.project``) and nearest pixel foreground.

    Args:
        masks: (B, V, H, W) bool, (H, W) = ``rig.max_image_size``.
        rig: the V cameras.
        points: (B, *, 3) world frame, metres (frame b's points tested against frame b's masks).

    Returns:
        (B, *, V) bool.
    """
    dims = _check_masks(masks, rig)
    check_tensor(points, "points")
    if points.dim() < 2 or points.shape[0] != dims["B"] or points.shape[-1] != 3:
        raise ValueError(f"points: expected shape ({dims['B']}, ..., 3), got {tuple(points.shape)}")
    lead = points.shape[1:-1]
    flat = points.reshape(dims["B"], -1, 3).to(device=rig.device, dtype=rig.dtype)  # (B, N, 3)
    pixels, _, ok = rig.project(flat, within_image=False)  # (B, V, N, 2), (B, V, N)
    h, w = rig.max_image_size
    col, row = (pixels + 0.5).floor().unbind(-1)  # (B, V, N) the nearest pixel, as the carving rounds
    size = rig.image_size[:, None].to(col.dtype)  # (V, 1, 2) each camera's own (H, W)
    ok = ok & (col >= 0) & (row >= 0) & (col < size[..., 1]) & (row < size[..., 0])
    index = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).long()
    fg = torch.gather(masks.flatten(2), 2, index) & ok  # (B, V, N)
    return fg.transpose(1, 2).reshape(dims["B"], *lead, rig.num_views)
