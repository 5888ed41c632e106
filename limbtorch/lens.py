"""The one lens model: OpenCV's Brown-Conrady distortion, its Jacobian, its inverse (Newton), where it folds,
and bounds on how far it moves points (for the carving's conservative tests).

Distortion vectors are ``(k1, k2, p1, p2, k3[, k4, k5, k6[, s1, s2, s3, s4]])`` (P in 5, 8, 12); coordinates are
undistorted normalised ``(x / z, y / z)`` in the camera frame. ``distort_points`` is the reference form
(out of place, differentiable: ``CameraRig.project``, ``undistort``, the bounds); ``distort_terms`` computes the
same polynomial in place and skips absent terms, for the carving's hot loops.

References:
    OpenCV ``cv::projectPoints`` (the distortion model); Brown, Decentering distortion of lenses, 1966.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["distort_points", "distort_terms", "distortion_bounds", "fold_radius", "largest_slope",
           "newton_undistort", "pixel_margin", "reprojection_error_px", "ring_bounds"]

_RADIUS_GRID_MAX = 20.0  # normalised radius (tan of ~87 deg) up to which the distortion is checked for folding
_RADIUS_GRID_STEPS = 40_000


def distort_points(x: Tensor, y: Tensor, coeffs: tuple[Tensor, ...], *, jacobian: bool = False
                   ) -> tuple[Tensor, ...]:
    """Brown-Conrady distortion of normalised points (out of place, differentiable), and its 2x2 Jacobian.

    The same model as ``kornia.geometry.calibration.distort_points`` (without sensor tilt); the rational
    (k4-k6) and thin-prism (s1-s4) terms are computed only when the coefficient vector has them.

    Args:
        x, y: (N,) undistorted normalised coordinates (any shape broadcasting with the coefficients).
        coeffs: P (N,) coefficient tensors, P in {5, 8, 12}: k1, k2, p1, p2, k3[, k4, k5, k6[, s1, s2, s3, s4]].
        jacobian: also return the Jacobian.

    Returns:
        xd, yd (N,) distorted normalised coordinates; with ``jacobian`` also j00, j01, j10, j11 (N,),
        d(xd, yd)/d(x, y).
    """
    k1, k2, p1, p2, k3 = coeffs[:5]
    r2 = x * x + y * y
    num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    rational = len(coeffs) >= 8
    if rational:
        k4, k5, k6 = coeffs[5:8]
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        g = num / den
    else:
        g = num
    xy2 = 2 * x * y
    xd = x * g + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * g + p1 * (r2 + 2 * y * y) + p2 * xy2
    prism = len(coeffs) >= 12
    if prism:
        s1, s2, s3, s4 = coeffs[8:12]
        xd = xd + r2 * (s1 + s2 * r2)
        yd = yd + r2 * (s3 + s4 * r2)
    if not jacobian:
        return xd, yd
    dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    dg = (dnum * den - num * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / (den * den) if rational else dnum
    cross = xy2 * dg + 2 * p1 * x + 2 * p2 * y
    j00 = g + 2 * x * x * dg + 2 * p1 * y + 6 * p2 * x
    j11 = g + 2 * y * y * dg + 6 * p1 * y + 2 * p2 * x
    j01, j10 = cross, cross
    if prism:
        sx, sy = 2 * (s1 + 2 * s2 * r2), 2 * (s3 + 2 * s4 * r2)
        j00, j01 = j00 + x * sx, j01 + y * sx
        j10, j11 = j10 + x * sy, j11 + y * sy
    return xd, yd, j00, j01, j10, j11


def distort_terms(x: Tensor, y: Tensor, r2: Tensor, *, present: tuple[float, ...], coeffs: tuple[Tensor, ...],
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


def fold_radius(dist: Tensor) -> Tensor:
    """(V,) first normalised radius r where d/dr [r g(r^2)] <= 0 (the radial model folds), inf if none."""
    d = dist.detach().to(torch.float64)
    r = torch.linspace(0.0, _RADIUS_GRID_MAX, _RADIUS_GRID_STEPS + 1, dtype=torch.float64, device=d.device)[1:]
    radial = d.clone()
    radial[:, 2:4] = 0  # tangential and thin prism do not decide the fold
    radial[:, 8:] = 0
    coeffs = tuple(c[:, None] for c in radial.unbind(-1))  # P (V, 1), broadcast against the (S,) radii
    slope = distort_points(r.expand(d.shape[0], -1), torch.zeros_like(r), coeffs, jacobian=True)[2]  # (V, S) dr_d/dr
    folds = slope <= 0
    first = torch.where(folds.any(1), folds.float().argmax(1), torch.full_like(folds[:, 0], -1, dtype=torch.long))
    prev = r[(first - 1).clamp_min(0)]
    return torch.where(first > 0, prev, torch.where(first == 0, r.new_zeros(()), r.new_tensor(float("inf"))))


def newton_undistort(x: Tensor, y: Tensor, tx: Tensor, ty: Tensor, coeffs: tuple[Tensor, ...], r_max: Tensor,
            iters: int) -> tuple[Tensor, Tensor]:
    """``iters`` Newton steps towards distort(x, y) = (tx, ty), kept inside the fold radius ``r_max``; all (N,)."""
    for _ in range(iters):
        xd, yd, j00, j01, j10, j11 = distort_points(x, y, coeffs, jacobian=True)
        ex, ey = xd - tx, yd - ty
        det = j00 * j11 - j01 * j10  # a singular or non-finite Jacobian gives a zero step
        dx = torch.nan_to_num((j11 * ex - j01 * ey) / det, nan=0.0, posinf=0.0, neginf=0.0)
        dy = torch.nan_to_num((j00 * ey - j10 * ex) / det, nan=0.0, posinf=0.0, neginf=0.0)
        x, y = x - dx, y - dy
        # Pulled back onto the fold circle where past it. Both branches stay finite for autograd (an infinite
        # r_max, or hypot at the origin, would give 0 * inf in the unused one).
        over = torch.hypot(x.detach(), y.detach()) > r_max
        length = torch.hypot(torch.where(over, x, 1.0), torch.where(over, y, 0.0))
        shrink = torch.where(over, (torch.where(over, r_max, 1.0) / length).clamp(max=1.0), 1.0)
        x, y = x * shrink, y * shrink
    return x, y


def reprojection_error_px(x: Tensor, y: Tensor, target: Tensor, coeffs: tuple[Tensor, ...], f: Tensor) -> Tensor:
    """(N,) pixel distance between distort(x, y) and the (N, 2) normalised target, focal lengths f (N, 2)."""
    xd, yd = distort_points(x, y, coeffs)
    return torch.hypot((xd - target[:, 0]) * f[:, 0], (yd - target[:, 1]) * f[:, 1])


def largest_slope(j00: Tensor, j01: Tensor, j10: Tensor, j11: Tensor) -> Tensor:
    """The largest singular value of 2x2 Jacobians given componentwise."""
    sq = j00.square() + j01.square() + j10.square() + j11.square()
    return ((sq + (sq.square() - 4 * (j00 * j11 - j01 * j10).square()).clamp_min(0).sqrt()) / 2).sqrt()


def distortion_bounds(dist: Tensor, valid_radius: Tensor, image_radius: Tensor) -> tuple[Tensor, Tensor]:
    """Per view: the largest slope (spectral norm of the Jacobian) of the distortion within a radius r_lim of
    the normalised image plane, and r_lim (the fold radius, or 1.5 x the image corners' radius if smaller).

    Args:
        dist: (V, P) coefficients; valid_radius: (V,) fold radii (``fold_radius``); image_radius: (V,) the
            largest undistorted radius of the image corners (``CameraRig.corner_radius``).

    Returns:
        slope (V,) and r_lim (V,), in the dtype of ``dist``.
    """
    r_lim = torch.minimum(valid_radius, 1.5 * image_radius)  # (V,)
    rad = torch.linspace(0, 1, 129, dtype=dist.dtype, device=dist.device)
    ang = torch.linspace(0, 2 * math.pi, 65, dtype=dist.dtype, device=dist.device)[:-1]
    unit = torch.stack(torch.meshgrid(rad, ang, indexing="ij"), -1).reshape(-1, 2)  # (S, 2) radius, angle
    xy = (r_lim[:, None, None] * unit[None, :, :1] * torch.stack([unit[:, 1].cos(), unit[:, 1].sin()], -1))
    x, y = xy[..., 0].t().double(), xy[..., 1].t().double()  # (S, V)
    _, _, *jacobian = distort_points(x, y, tuple(dist.double().unbind(1)), jacobian=True)  # (S, V) each
    return (largest_slope(*jacobian).amax(0) * 1.05).to(dist.dtype), r_lim  # 5 % for the gaps between samples


def ring_bounds(dist: Tensor, valid_radius: Tensor, r_lim: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per view, rings k of the undistorted normalised plane (radii between inner[k] and the next ring's,
    up to the valid radius), each (V, K): inner; lambda, the smallest eigenvalue of the symmetric part of the
    distortion's Jacobian within the ring's outer radius, as sampled (less 5 %; 0 when not positive, and 0
    everywhere for a view whose valid radius is infinite, as ``CameraRig`` accepts points at any radius
    there, or whose r_lim is not finite); low and high, estimates of the extremes of |f| in the ring (its
    samples' extremes -+ 1.05 x their largest slope x the ring cell's diagonal).

    Args:
        dist: (V, P) coefficients; valid_radius: (V,) fold radii; r_lim: (V,) from ``distortion_bounds``.
    """
    dtype, device = dist.dtype, dist.device
    dist, r_lim, valid = dist.double(), r_lim.double(), valid_radius.double()  # (V, P), (V,), (V,)
    covered = valid.isfinite() & r_lim.isfinite() & (r_lim > 0)  # rings can hold every valid point
    r_lim = torch.where(covered, r_lim, 1.0)
    outer = torch.where(covered, torch.maximum(valid, r_lim), 1.0)
    inside, beyond = (torch.linspace(0, 1, n, dtype=torch.float64, device=device) for n in (1025, 513))
    radii = torch.cat([r_lim[:, None] * inside, r_lim[:, None] + (outer - r_lim)[:, None] * beyond[1:]], 1)  # (V, R)
    n_ang = 64
    ang = torch.arange(n_ang, dtype=torch.float64, device=device) * (2 * math.pi / n_ang)
    x, y = radii[..., None] * ang.cos(), radii[..., None] * ang.sin()  # (V, R, A)
    xd, yd, j00, j01, j10, j11 = distort_points(x, y, tuple(dist[:, :, None, None].unbind(1)), jacobian=True)
    sym = (j00 + j11) / 2 - (((j00 - j11) / 2).square() + ((j01 + j10) / 2).square()).sqrt()  # (V, R, A)
    slope = largest_slope(j00, j01, j10, j11)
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
    return tuple(t.to(dtype) for t in (radii, lam, low, high))  # type: ignore[return-value]



def pixel_margin(K: Tensor, rings: tuple[Tensor, Tensor, Tensor, Tensor], radius: Tensor) -> Tensor:
    """(B, V) how far, in undistorted normalised coordinates, a valid point whose nearest pixel is a given
    one can lie from that pixel centre's ray, for pixels whose rays are within ``radius`` (B, V) of the axis;
    inf where no bound holds.

    With f the distortion, q_c the centre's ray and q the point: |f(q) - f(q_c)| <= delta, half the pixel
    square's diagonal (normalised), and along the segment from q_c to q (inside radius max |q|, |q_c|)
    (q - q_c) . (f(q) - f(q_c)) >= lambda |q - q_c|^2, lambda the smallest eigenvalue of the symmetric part of
    f's Jacobian there, so |q - q_c| <= delta / lambda. A point in ring k of ``ring_bounds`` can be that far
    only if the ring's inner radius minus ``radius`` is below delta / lambda_k and the ring's smallest |f| is
    within delta of the pixels' largest |f|; the margin is the largest bound of such rings, plus 10 %. The
    rings cover every valid point (the valid radius is finite, else lambda is 0); lambda and |f| are sampled
    (1,025 rings to r_lim, 64 angles), so the bound assumes the Jacobian does not dip between rings. K's skew,
    which the projection ignores, only widens delta.

    Args:
        K: (V, 3, 3) intrinsics; rings: ``ring_bounds`` of the views; radius: (B, V).
    """
    k = K
    delta = 0.5 * (k[:, 0, 0].reciprocal().square() + k[:, 1, 1].reciprocal().square()).sqrt()
    delta = (delta * (1 + (k[:, 0, 1] / k[:, 1, 1]).abs()))[:, None]  # (V, 1)
    inner, lam, low, high = rings  # (V, K) each
    radius = radius[..., None]  # (B, V, 1)
    reach_d = torch.where(inner <= radius, high, 0.0).amax(-1, keepdim=True) + delta  # (B, V, 1) largest |f(q)|
    reach = delta / lam  # (V, K); inf where lambda is 0
    reachable = ~(inner >= radius + reach) & ~(low > reach_d)  # (B, V, K); NaN bounds count as reachable
    return (torch.where(reachable, reach, 0.0).amax(-1) * 1.1).nan_to_num(nan=math.inf, posinf=math.inf)

