"""Silhouette boxes: each view's foreground in undistorted normalised coordinates, and the interval of a ray
that lies inside every other view's box. The ray sampler cuts its segments to that interval, so the exact tests
are spared steps that would fail (under the sampling assumption stated in ``limbtorch.lens.pixel_margin``)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch.cameras import CameraRig
from limbtorch.carving.table import RayTable
from limbtorch.lens import pixel_margin

_CULL_AREA = 0.5  # rays are clipped to the views' silhouette boxes when one covers less of its image than this


def _silhouette_boxes(masks: Tensor, rig: CameraRig, table: RayTable, fg: Tensor, counts: Tensor
                      ) -> Tensor | None:
    """Per frame and view, a box [x_lo, x_hi, y_lo, y_hi] in undistorted normalised coordinates that holds
    every point whose nearest pixel is foreground: the box of the foreground pixel centres' rays (the ray
    table) widened by ``lens.pixel_margin`` out to the box's corners. (B, V, 4); NaN for the views not to clip by
    (no foreground, a foreground pixel of no valid ray, or no slope bound that far out). None when no box
    covers less than ``_CULL_AREA`` of its image's (clipping would gain little).

    Args:
        masks: (B, V, H, W) bool; fg: (F,) their foreground pixels, flat, in order, and counts (B*V,) per
            frame and view (``_draw_pixels``).
    """
    b, v, h, w = masks.shape
    frame = torch.arange(b, device=fg.device).repeat_interleave(v)  # (B*V,)
    cell = fg if b == 1 else fg - torch.repeat_interleave(frame * (v * h * w), counts, output_size=fg.numel())
    x, y = table.normalized.reshape(-1, 2).index_select(0, cell).unbind(1)  # (F,) each, cell into V*H*W
    bad = ~table.valid.reshape(-1).index_select(0, cell)
    values = torch.stack([x, -x, y, -y]).masked_fill_(bad, math.nan)  # (4, F)
    low = _segment_minima(values, counts)
    # low: (B*V, 4) minima of x, -x, y, -y; NaN: a bad ray, inf: no foreground
    box = low * values.new_tensor([1.0, -1.0, 1.0, -1.0])  # (B*V, 4) [x_lo, x_hi, y_lo, y_hi]
    corner = torch.hypot(low[:, :2].abs().amax(1), low[:, 2:].abs().amax(1))  # (B*V,) >= every pixel's radius
    margin = pixel_margin(rig.K, table.rings, corner.view(b, v)).view(-1, 1)  # (B*V, 1)
    box += margin * values.new_tensor([-1.0, 1.0, -1.0, 1.0])
    corners = table.normalized[:, :: h - 1 or 1, :: w - 1 or 1].flatten(1, 2)  # (V, 4, 2) image corners
    image = (corners.amax(1) - corners.amin(1)).prod(-1).repeat(b)  # (B*V,) the images' normalised areas
    area = (box[:, 1] - box[:, 0]) * (box[:, 3] - box[:, 2])
    if not bool((area < _CULL_AREA * image).any()):  # NaN or inf areas never qualify
        return None
    unusable = low.isnan().any(1) | (low[:, 0] == math.inf) | ~margin[:, 0].isfinite()  # bad ray, none, no bound
    return box.masked_fill_(unusable[:, None], math.nan).reshape(b, v, 4)


def _segment_minima(values: Tensor, counts: Tensor, *, scatter: bool | None = None) -> Tensor:
    """Minima of consecutive segments of the columns of (C, N) ``values``, ``counts`` (S,) columns each (summing
    to N): (S, C), inf for empty segments, NaN where a segment holds one. By S contiguous reductions on
    the CPU (``scatter_reduce`` is ~10x slower there), by one ``scatter_reduce`` elsewhere (``scatter``
    forces either)."""
    if scatter is None:
        scatter = values.device.type != "cpu"
    if scatter:
        key = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts,
                                      output_size=values.shape[1])  # (N,) segment of each column
        out = values.new_full((counts.numel(), values.shape[0]), math.inf)
        return out.scatter_reduce_(0, key[:, None].expand(-1, values.shape[0]), values.t(), "amin")
    none = values.new_full((values.shape[0],), math.inf)
    return torch.stack([part.amin(1) if part.shape[1] else none for part in values.split(counts.tolist(), 1)])


def _box_interval(rig: CameraRig, own: Tensor, dirs: Tensor, boxes_2d: Tensor, need: int | None = None
                  ) -> tuple[Tensor, Tensor]:
    """For (B, M) rays from the centres of cameras ``own`` along (B, M, 3) ``dirs``: the interval [lo, hi]
    of t whose points lie inside the (B, V, 4) undistorted boxes of every other view (NaN boxes are left
    out), widened by 0.1 mm + 1e-4 |t| against rounding; empty intervals have lo > hi. Returns (B, M) each.

    In a camera's frame the ray is a + t b; for z > 0 each box side is alpha + beta t >= 0 (e.g.
    x - x_lo z >= 0; points meeting all four have z >= 0, and those with z <= 0 fail the exact test anyway),
    alpha = n . a per frame, side, view and source camera, beta = (n R) . d per ray: one batched matmul. A side
    with beta > 0 bounds t below by -alpha / beta, one with beta < 0 above; the sides of the own view and of
    unusable boxes get -alpha = -inf, which bounds nothing. |alpha| < 1e-30 counts as +1e-30 (a wider
    interval), so that beta = +-0 never gives 0 x inf; NaN bounds (non-finite directions) bound nothing.

    With ``need`` (k of V: the points must lie in at least ``need`` of the other views' boxes), each view's own
    interval is formed and [lo, hi] spans the points inside ``need`` of them: lo the (need + 1)-th smallest of
    the views' lower ends (the own view's is -inf), hi the (need + 1)-th largest of their upper ends.
    """
    n_views, (b, m) = rig.num_views, own.shape
    usable = ~boxes_2d[..., 0].isnan()  # (B, V)
    x_lo, x_hi, y_lo, y_hi = boxes_2d.nan_to_num(0.0).unbind(-1)  # (B, V) each
    one, zero = torch.ones_like(x_lo), torch.zeros_like(x_lo)
    normals = torch.stack([torch.stack(n, -1) for n in ((one, zero, -x_lo), (-one, zero, x_hi), (zero, one, -y_lo),
                                                         (zero, -one, y_hi))], 2)  # (B, V, 4, 3) side normals
    centre = torch.einsum("jab,sb->jas", rig.R, rig.centers) + rig.t[..., None]  # (V, 3, V_own) in each view
    neg_alpha = (normals @ centre).neg_()  # (B, V, 4, V_own)
    neg_alpha = torch.where(neg_alpha.abs() < 1e-30, -1e-30, neg_alpha)  # |alpha| < 1e-30 as +1e-30 (see below)
    other = torch.arange(n_views, device=own.device)[:, None] != torch.arange(n_views, device=own.device)
    neg_alpha.masked_fill_(~(other[None, :, None] & usable[..., None, None]), -math.inf)
    cut = torch.gather(neg_alpha.view(b, 4 * n_views, n_views), 2, own[:, None].expand(b, 4 * n_views, m))
    inv = torch.bmm((normals @ rig.R).view(b, 4 * n_views, 3), dirs.transpose(1, 2)).reciprocal_()  # (B, 4V, M)
    cut.mul_(inv)  # -alpha / beta; a side parallel to the ray (beta = +-0): +-inf, empty or unbounded
    bound = inv.mul_(math.inf)  # sign(beta) inf (1 / beta keeps the sign of a zero): + for a lower bound
    if need is None:
        lo = torch.minimum(cut, bound).amax(1).nan_to_num_(nan=-math.inf, posinf=math.inf, neginf=-math.inf)  # (B, M)
        hi = torch.maximum(cut, bound).amin(1).nan_to_num_(nan=math.inf, posinf=math.inf, neginf=-math.inf)
    else:
        per_lo = torch.minimum(cut, bound).view(b, n_views, 4, m).amax(2).nan_to_num_(nan=-math.inf)  # (B, V, M)
        per_hi = torch.maximum(cut, bound).view(b, n_views, 4, m).amin(2).nan_to_num_(nan=math.inf)
        lo = _order_statistic(per_lo, need)  # (B, M)
        hi = _order_statistic(per_hi, need, largest=True)
    return lo * (1 - 1e-4 * lo.sign()) - 1e-4, hi * (1 + 1e-4 * hi.sign()) + 1e-4  # +-inf stay +-inf


def _order_statistic(values: Tensor, k: int, *, largest: bool = False) -> Tensor:
    """The k-th smallest (0-based; with ``largest`` the k-th largest) of (B, V, M) NaN-free values along V: (B, M).

    An odd-even transposition network (V rounds of elementwise minimum and maximum of neighbouring rows): the same
    values as ``values.sort(1).values[:, k]``, and for the few views of a rig some 10x faster on the CPU than
    ``sort`` along a short middle dimension (4 x 35,000 float64: 0.18 ms against 2.3 ms; 16 views: 7.0 against
    14.4 ms for both ends). Off the CPU, ``sort`` (one kernel launch instead of V^2 / 2).
    """
    n = values.shape[1]
    if not 0 <= k < n:
        raise ValueError(f"k: expected an index in [0, {n}), got {k}")
    if values.device.type != "cpu":  # one sort kernel rather than V^2 / 2 small ones
        return values.sort(1, descending=largest).values[:, k]
    rows = list(values.unbind(1))
    for step in range(n):
        for i in range(step % 2, n - 1, 2):
            rows[i], rows[i + 1] = torch.minimum(rows[i], rows[i + 1]), torch.maximum(rows[i], rows[i + 1])
    return rows[n - 1 - k if largest else k]
