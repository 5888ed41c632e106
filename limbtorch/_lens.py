"""Bounds on a camera's distortion, and the silhouette boxes the ray sampler clips its rays to.

``_distortion_bounds``: how far projections can move (the dense hull's coarse-to-fine pass). ``_pixel_margin``:
how far a valid point whose nearest pixel is a given one can lie from that pixel centre's ray, which widens
``_silhouette_boxes`` (each view's foreground in undistorted normalised coordinates); ``_box_interval`` cuts a
ray to the part that lies in every other view's box, so the exact tests are spared steps that would fail
(under the sampling assumption stated in ``_pixel_margin``).
"""

from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from limbtorch.cameras import CameraRig, _distort_with_jacobian

if TYPE_CHECKING:
    from limbtorch.carving import RayTable

_CULL_AREA = 0.5  # rays are clipped to the views' silhouette boxes when one covers less of its image than this


def _silhouette_boxes(masks: Tensor, rig: CameraRig, table: RayTable, fg: Tensor, counts: Tensor
                      ) -> Tensor | None:
    """Per frame and view, a box [x_lo, x_hi, y_lo, y_hi] in undistorted normalised coordinates that holds
    every point whose nearest pixel is foreground: the box of the foreground pixel centres' rays (the ray
    table) widened by ``_pixel_margin`` out to the box's corners. (B, V, 4); NaN for the views not to clip by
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
    margin = _pixel_margin(rig, corner.view(b, v)).view(-1, 1)  # (B*V, 1)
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


def _box_interval(rig: CameraRig, own: Tensor, dirs: Tensor, boxes_2d: Tensor) -> tuple[Tensor, Tensor]:
    """For (B, M) rays from the centres of cameras ``own`` along (B, M, 3) ``dirs``: the interval [lo, hi]
    of t whose points lie inside the (B, V, 4) undistorted boxes of every other view (NaN boxes are left
    out), widened by 0.1 mm + 1e-4 |t| against rounding; empty intervals have lo > hi. Returns (B, M) each.

    In a camera's frame the ray is a + t b; for z > 0 each box side is alpha + beta t >= 0 (e.g.
    x - x_lo z >= 0; points meeting all four have z >= 0, and those with z <= 0 fail the exact test anyway),
    alpha = n . a per frame, side, view and source camera, beta = (n R) . d per ray: one batched matmul. A side
    with beta > 0 bounds t below by -alpha / beta, one with beta < 0 above; the sides of the own view and of
    unusable boxes get -alpha = -inf, which bounds nothing. |alpha| < 1e-30 counts as +1e-30 (a wider
    interval), so that beta = +-0 never gives 0 x inf; NaN bounds (non-finite directions) bound nothing.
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
    lo = torch.minimum(cut, bound).amax(1).nan_to_num_(nan=-math.inf, posinf=math.inf, neginf=-math.inf)  # (B, M)
    hi = torch.maximum(cut, bound).amin(1).nan_to_num_(nan=math.inf, posinf=math.inf, neginf=-math.inf)
    return lo * (1 - 1e-4 * lo.sign()) - 1e-4, hi * (1 + 1e-4 * hi.sign()) + 1e-4  # +-inf stay +-inf


def _distort(x: Tensor, y: Tensor, r2: Tensor, dist: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV's distortion of normalised coordinates; ``dist[:, i]`` must broadcast against x (P in 5, 8, 12);
    x and y are overwritten."""
    coeffs = dist.unbind(1)
    return _distort_terms(x, y, r2, present=(1.0,) * len(coeffs), coeffs=coeffs, two_p1=2 * coeffs[2],
                          two_p2=2 * coeffs[3], one=1.0)


def _distort_terms(x: Tensor, y: Tensor, r2: Tensor, *, present: tuple[float, ...], coeffs: tuple[Tensor, ...],
                   two_p1: Tensor, two_p2: Tensor, one: Tensor | float) -> tuple[Tensor, Tensor]:
    """The distortion with coefficient tensors ``coeffs`` (P, each broadcasting against x), skipping the
    terms whose ``present`` entry is 0; x and y are overwritten.

    x_d = x a + p2 r2 and y_d = y a + p1 r2 with a = radial + 2 p1 y + 2 p2 x (OpenCV's tangential terms,
    regrouped), plus the thin-prism terms.
    """
    c, ct = present, coeffs
    a = _one_plus_poly(r2, c, ct, (0, 1, 4), one)  # 1 + k1 r2 + k2 r4 + k3 r6, or None when 1
    if len(c) >= 8 and any(c[5:8]):
        den = _one_plus_poly(r2, c, ct, (5, 6, 7), one)
        a = den.reciprocal_() if a is None else a.div_(den)
    if c[2] or c[3]:
        a = (torch.ones_like(x) if a is None else a).addcmul_(y, two_p1).addcmul_(x, two_p2)
    if a is not None:
        x, y = x.mul_(a), y.mul_(a)
    if c[3]:
        x.addcmul_(r2, ct[3])
    if c[2]:
        y.addcmul_(r2, ct[2])
    if len(c) >= 12 and any(c[8:12]):
        r4 = r2 * r2
        x.add_(ct[8] * r2).add_(ct[9] * r4)
        y.add_(ct[10] * r2).add_(ct[11] * r4)
    return x, y


def _one_plus_poly(r2: Tensor, c: tuple[float, ...], ct: tuple[Tensor, ...], terms: tuple[int, ...],
                   one: Tensor | float) -> Tensor | None:
    """1 + ct[terms[0]] r2 + ct[terms[1]] r2^2 + ... (a new tensor, Horner's scheme), or None when those
    coefficients are all absent (``c`` zero there)."""
    n = max((i + 1 for i, term in enumerate(terms) if c[term]), default=0)
    if n == 0:
        return None
    out = r2 * ct[terms[n - 1]]
    for term in reversed(terms[:n - 1]):
        out.add_(ct[term]).mul_(r2)
    return out.add_(one)


def _largest_slope(j00: Tensor, j01: Tensor, j10: Tensor, j11: Tensor) -> Tensor:
    """The largest singular value of 2x2 Jacobians given componentwise."""
    sq = j00.square() + j01.square() + j10.square() + j11.square()
    return ((sq + (sq.square() - 4 * (j00 * j11 - j01 * j10).square()).clamp_min(0).sqrt()) / 2).sqrt()


_BOUNDS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # rig -> _distortion_bounds (rigs are frozen)


def _distortion_bounds(rig: CameraRig) -> tuple[Tensor, Tensor]:
    """Per view: the largest slope (spectral norm of the Jacobian) of the distortion within a radius r_lim of
    the normalised image plane, and r_lim (the fold radius, or 1.5 x the image corners' radius if smaller)."""
    if rig not in _BOUNDS:
        _BOUNDS[rig] = _compute_bounds(rig)
    return _BOUNDS[rig]


def _pixel_margin(rig: CameraRig, radius: Tensor) -> Tensor:
    """(B, V) how far, in undistorted normalised coordinates, a valid point whose nearest pixel is a given
    one can lie from that pixel centre's ray, for pixels whose rays are within ``radius`` (B, V) of the axis;
    inf where no bound holds.

    With f the distortion, q_c the centre's ray and q the point: |f(q) - f(q_c)| <= delta, half the pixel
    square's diagonal (normalised), and along the segment from q_c to q (inside radius max |q|, |q_c|)
    (q - q_c) . (f(q) - f(q_c)) >= lambda |q - q_c|^2, lambda the smallest eigenvalue of the symmetric part of
    f's Jacobian there, so |q - q_c| <= delta / lambda. A point in ring k of ``_clip_bounds`` can be that far
    only if the ring's inner radius minus ``radius`` is below delta / lambda_k and the ring's smallest |f| is
    within delta of the pixels' largest |f|; the margin is the largest bound of such rings, plus 10 %. The
    rings cover every valid point (the valid radius is finite, else lambda is 0); lambda and |f| are sampled
    (1,025 rings to r_lim, 64 angles), so the bound assumes the Jacobian does not dip between rings. K's skew,
    which the projection ignores, only widens delta.
    """
    k = rig.K
    delta = 0.5 * (k[:, 0, 0].reciprocal().square() + k[:, 1, 1].reciprocal().square()).sqrt()
    delta = (delta * (1 + (k[:, 0, 1] / k[:, 1, 1]).abs()))[:, None]  # (V, 1)
    inner, lam, low, high = _clip_bounds(rig)  # (V, K) each
    radius = radius[..., None]  # (B, V, 1)
    reach_d = torch.where(inner <= radius, high, 0.0).amax(-1, keepdim=True) + delta  # (B, V, 1) largest |f(q)|
    reach = delta / lam  # (V, K); inf where lambda is 0
    reachable = ~(inner >= radius + reach) & ~(low > reach_d)  # (B, V, K); NaN bounds count as reachable
    return (torch.where(reachable, reach, 0.0).amax(-1) * 1.1).nan_to_num(nan=math.inf, posinf=math.inf)


_CLIP: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # rig -> _clip_bounds (rigs are frozen)


def _clip_bounds(rig: CameraRig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per view, rings k of the undistorted normalised plane (radii between inner[k] and the next ring's,
    up to the valid radius), each (V, K): inner; lambda, the smallest eigenvalue of the symmetric part of the
    distortion's Jacobian within the ring's outer radius, as sampled (less 5 %; 0 when not positive, and 0
    everywhere for a view whose valid radius is infinite, as ``CameraRig`` accepts points at any radius
    there, or whose r_lim is not finite); low and high, estimates of the extremes of |f| in the ring (its
    samples' extremes -+ 1.05 x their largest slope x the ring cell's diagonal)."""
    if rig not in _CLIP:
        _CLIP[rig] = _compute_clip_bounds(rig)
    return _CLIP[rig]


def _compute_clip_bounds(rig: CameraRig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    _, r_lim = _distortion_bounds(rig)
    dist, r_lim, valid = rig.dist.double(), r_lim.double(), rig.valid_radius.double()  # (V, P), (V,), (V,)
    covered = valid.isfinite() & r_lim.isfinite() & (r_lim > 0)  # rings can hold every valid point
    r_lim = torch.where(covered, r_lim, 1.0)
    outer = torch.where(covered, torch.maximum(valid, r_lim), 1.0)
    inside, beyond = (torch.linspace(0, 1, n, dtype=torch.float64, device=rig.device) for n in (1025, 513))
    radii = torch.cat([r_lim[:, None] * inside, r_lim[:, None] + (outer - r_lim)[:, None] * beyond[1:]], 1)  # (V, R)
    n_ang = 64
    ang = torch.arange(n_ang, dtype=torch.float64, device=rig.device) * (2 * math.pi / n_ang)
    x, y = radii[..., None] * ang.cos(), radii[..., None] * ang.sin()  # (V, R, A)
    xd, yd, j00, j01, j10, j11 = _distort_with_jacobian(x, y, tuple(dist[:, :, None, None].unbind(1)))
    sym = (j00 + j11) / 2 - (((j00 - j11) / 2).square() + ((j01 + j10) / 2).square()).sqrt()  # (V, R, A)
    slope = _largest_slope(j00, j01, j10, j11)
    size = (xd.square() + yd.square()).sqrt()  # (V, R, A)
    # Ring k spans radii[k] .. radii[k + 1] (the last ring is its outer circle alone).
    nxt = torch.cat([radii[:, 1:], radii[:, -1:]], 1)
    diagonal = ((nxt - radii).square() + (nxt * (2 * math.pi / n_ang)).square()).sqrt()  # (V, R)

    def pair(t: Tensor, how: str) -> Tensor:  # (V, R): over a ring's samples and the next ring's
        t = t.amin(-1) if how == "min" else t.amax(-1)
        t2 = torch.cat([t[:, 1:], t[:, -1:]], 1)
        return torch.minimum(t, t2) if how == "min" else torch.maximum(t, t2)

    gap = 1.05 * pair(slope, "max") * diagonal
    lam = pair(sym, "min").cummin(1).values
    lam = torch.where((lam > 0) & covered[:, None], 0.95 * lam, 0.0)
    low, high = pair(size, "min") - gap, pair(size, "max") + gap
    return tuple(t.to(rig.dtype) for t in (radii, lam, low, high))  # type: ignore[return-value]


def _compute_bounds(rig: CameraRig) -> tuple[Tensor, Tensor]:
    h, w = rig.max_image_size
    corners = torch.tensor([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]], dtype=rig.dtype,
                           device=rig.device)
    view = torch.arange(rig.num_views, device=rig.device).repeat_interleave(4)
    r_img = rig.undistort(view, corners.repeat(rig.num_views, 1)).norm(dim=-1).reshape(-1, 4).amax(1)  # (V,)
    r_lim = torch.minimum(rig.valid_radius, 1.5 * r_img)  # (V,)
    rad = torch.linspace(0, 1, 129, dtype=rig.dtype, device=rig.device)
    ang = torch.linspace(0, 2 * math.pi, 65, dtype=rig.dtype, device=rig.device)[:-1]
    unit = torch.stack(torch.meshgrid(rad, ang, indexing="ij"), -1).reshape(-1, 2)  # (S, 2) radius, angle
    xy = (r_lim[:, None, None] * unit[None, :, :1] * torch.stack([unit[:, 1].cos(), unit[:, 1].sin()], -1))
    x, y = xy[..., 0].t().double(), xy[..., 1].t().double()  # (S, V)
    _, _, *jacobian = _distort_with_jacobian(x, y, tuple(rig.dist.double().unbind(1)))  # (S, V) each
    return (_largest_slope(*jacobian).amax(0) * 1.05).to(rig.dtype), r_lim  # 5 % for the gaps between samples
