"""Deliberately naive references: Python loops over pixels, frames, rays, steps, views and voxels.

Run them at tiny sizes only; the batched library functions must agree with them. Later stages append theirs.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import torch
import torch.nn.functional as F
from torch import Tensor

from limbtorch.cameras import CameraRig

__all__ = ["carve_rays_loop", "crop_one", "em_pixel", "fit_pixel", "foreground_pixel", "gaussian_or_split",
           "nearest_pose_loop", "pixel_lookup", "ray_box_faces", "refine_loop", "score_candidates_loop",
           "segment_distance_one", "visual_hull_loop"]


# ---------------------------------------------------------------------- silhouettes
def _log_normal(x: list[float], mean: list[float], var: list[float]) -> float:
    return sum(-0.5 * ((xc - m) ** 2 / s + math.log(2 * math.pi * s)) for xc, m, s in zip(x, mean, var, strict=True))


def _logsumexp(values: list[float]) -> float:
    top = max(values)
    if top == -math.inf:
        return -math.inf
    return top + math.log(sum(math.exp(v - top) for v in values))


def em_pixel(samples: Tensor, components: int, iters: int, tol: float, var_floor: float
             ) -> tuple[Tensor, Tensor, Tensor]:
    """EM for one pixel, frame by frame and component by component, in Python floats.

    The same algorithm as ``BackgroundModel.fit`` (quantile initialisation: frames sorted by brightness (channel sum),
    stable, split into G equal groups; E-step, then stop when the mean log-likelihood per frame improved by
    less than ``tol``, after which one more M-step is still applied).

    Args:
        samples: (T, C) float64 values in [0, 1].

    Returns:
        means (G, C), variances (G, C), weights (G,), float64.
    """
    x = samples.tolist()
    n_frames, n_ch = len(x), len(x[0])
    brightness = samples.sum(-1)  # torch's sum, so ties sort the same way
    order = sorted(range(n_frames), key=lambda t: float(brightness[t]))
    resp = [[0.0] * components for _ in range(n_frames)]
    for rank, t in enumerate(order):
        resp[t][rank * components // n_frames] = 1.0

    def m_step(resp: list[list[float]], old: tuple | None) -> tuple[list, list, list]:
        means, var, weights = [], [], []
        for g in range(components):
            count = sum(resp[t][g] for t in range(n_frames))
            if old is not None and count < 1e-6:
                means.append(old[0][g])
                var.append(old[1][g])
            else:
                c = max(count, 1e-12)
                mu = [sum(resp[t][g] * x[t][ch] for t in range(n_frames)) / c for ch in range(n_ch)]
                sq = [sum(resp[t][g] * x[t][ch] ** 2 for t in range(n_frames)) / c for ch in range(n_ch)]
                means.append(mu)
                var.append([max(sq[ch] - mu[ch] ** 2, var_floor) for ch in range(n_ch)])
            weights.append(count / n_frames)
        return means, var, weights

    params = m_step(resp, None)
    prev = -math.inf
    for _ in range(iters):
        total = 0.0
        for t in range(n_frames):
            logs = [math.log(max(params[2][g], 1e-30)) + _log_normal(x[t], params[0][g], params[1][g])
                    for g in range(components)]
            lse = _logsumexp(logs)
            total += lse
            resp[t] = [math.exp(v - lse) for v in logs]
        loglik = total / n_frames
        params = m_step(resp, params)
        if loglik - prev < tol:
            break
        prev = loglik
    means, var, weights = params
    return (torch.tensor(means, dtype=torch.float64), torch.tensor(var, dtype=torch.float64),
            torch.tensor(weights, dtype=torch.float64))


def gaussian_or_split(samples: Tensor, components: int, var_floor: float, margin: float
                      ) -> tuple[list[float], list[float], bool]:
    """``BackgroundModel.fit``'s first pass for one pixel, frame by frame: its Gaussian and whether the brightness split
    is the more likely start.

    Frame t goes to group k = #{j in 1..G-1 : b_t > z_j s}, with b_t = u . (x_t - mean) along the main axis u (three
    power iterations on the C x C covariance from the column of the most variable channel), s = sqrt(mean_t b_t^2)
    and z_j = Phi^-1(j / G); the groups' shares and means with their pooled within-group variance (floored) make a
    mixture (empty groups left out), compared with the Gaussian by mean log-likelihood per frame.

    Args:
        samples: (T, C) float64 values in [0, 1].

    Returns:
        mean (C,), floored variance (C,), and True where the split beats the Gaussian by more than ``margin`` nats.
    """
    x = samples.tolist()
    n_frames, n_ch = len(x), len(x[0])
    mean = [sum(row[c] for row in x) / n_frames for c in range(n_ch)]
    raw = [sum((row[c] - mean[c]) ** 2 for row in x) / n_frames for c in range(n_ch)]
    var = [max(r, var_floor) for r in raw]
    ll_one = sum(-0.5 * (math.log(2 * math.pi * var[c]) + raw[c] / var[c]) for c in range(n_ch))
    if components == 1:
        return mean, var, False
    cov = [[sum((row[c] - mean[c]) * (row[e] - mean[e]) for row in x) / n_frames for e in range(n_ch)]
           for c in range(n_ch)]
    axis = cov[max(range(n_ch), key=lambda c: (raw[c], -c))]  # the column of the most variable channel (first of ties)
    for _ in range(3):  # power iterations towards the first principal axis
        axis = [sum(cov[c][e] * axis[e] for e in range(n_ch)) for c in range(n_ch)]
        norm = max(math.sqrt(sum(u * u for u in axis)), 1e-30)
        axis = [u / norm for u in axis]
    b = [sum(axis[c] * (row[c] - mean[c]) for c in range(n_ch)) for row in x]
    spread = math.sqrt(sum(bt * bt for bt in b) / n_frames)
    z = [NormalDist().inv_cdf(j / components) for j in range(1, components)]
    group = [sum(bt > zj * spread for zj in z) for bt in b]
    group_mean = {}  # group -> mean (C,), for the groups with frames
    for g in sorted(set(group)):
        rows = [row for row, k in zip(x, group, strict=True) if k == g]
        group_mean[g] = [sum(row[c] for row in rows) / len(rows) for c in range(n_ch)]
    pooled = [max(sum((row[c] - group_mean[k][c]) ** 2 for row, k in zip(x, group, strict=True)) / n_frames, var_floor)
              for c in range(n_ch)]  # the within-group variance, pooled over the groups
    parts = [(group.count(g) / n_frames, mu) for g, mu in group_mean.items()]
    ll_split = sum(_logsumexp([math.log(w) + _log_normal(row, mu, pooled) for w, mu in parts]) for row in x) / n_frames
    return mean, var, ll_split > ll_one + margin


def fit_pixel(samples: Tensor, components: int, iters: int, tol: float, var_floor: float
              ) -> tuple[Tensor, Tensor, Tensor]:
    """``BackgroundModel.fit`` for one pixel: ``em_pixel`` where ``gaussian_or_split`` (margin ``tol``) says the split
    is the more likely start, else the pixel's Gaussian as G equal components with weights 1 / G.

    Returns:
        means (G, C), variances (G, C), weights (G,), float64.
    """
    mean, var, split = gaussian_or_split(samples, components, var_floor, tol)
    if split:
        return em_pixel(samples, components, iters, tol, var_floor)
    return (torch.tensor([mean] * components, dtype=torch.float64),
            torch.tensor([var] * components, dtype=torch.float64),
            torch.full((components,), 1.0 / components, dtype=torch.float64))


def foreground_pixel(x: Tensor, means: Tensor, var: Tensor, weights: Tensor, prior_fg: float) -> bool:
    """P(fg) >= P(bg) for one pixel: prior_fg * 1 >= (1 - prior_fg) * sum_g w_g N(x | g); x (C,) in [0, 1]."""
    density = 0.0
    for g in range(means.shape[0]):
        log_n = _log_normal(x.tolist(), means[g].tolist(), var[g].tolist())
        density += float(weights[g]) * math.exp(log_n)
    return prior_fg >= (1.0 - prior_fg) * density


# ---------------------------------------------------------------------- carving
def ray_box_faces(origin: list[float], direction: list[float], box: list[list[float]]
                  ) -> tuple[float, float, bool]:
    """Ray-box intersection face by face (the paper's way: each of the six rectangles tested in turn).

    Returns (t_near, t_far, hit) for the half-line t >= 0; t_near = 0 when the origin is inside the box.
    """
    lo, hi = box
    hits = []
    for axis in range(3):
        if direction[axis] == 0:
            continue
        for plane in (lo[axis], hi[axis]):
            t = (plane - origin[axis]) / direction[axis]
            if t < 0:
                continue
            point = [origin[a] + t * direction[a] for a in range(3)]
            scale = [max(1.0, abs(lo[a]), abs(hi[a])) for a in range(3)]
            if all(lo[a] - 1e-12 * scale[a] <= point[a] <= hi[a] + 1e-12 * scale[a] for a in range(3) if a != axis):
                hits.append(t)
    inside = all(lo[a] <= origin[a] <= hi[a] for a in range(3))
    if inside:
        return 0.0, max(hits) if hits else 0.0, True
    if not hits:
        return 0.0, 0.0, False
    return min(hits), max(hits), True


def pixel_lookup(rig: CameraRig, mask: Tensor, view: int, point: Tensor) -> bool:
    """Whether one point is foreground in one view: ``rig.project`` alone, then the nearest pixel."""
    pixels, _, valid = rig.project(point.reshape(1, 3))  # (V, 1, 2), (V, 1, 1)
    if not bool(valid[view, 0]):
        return False
    u, v = (float(c) for c in pixels[view, 0])
    col, row = math.floor(u + 0.5), math.floor(v + 0.5)
    h, w = rig.sizes[view]
    if not (0 <= col < w and 0 <= row < h):
        return False
    return bool(mask[row, col])


def carve_rays_loop(masks: Tensor, rig: CameraRig, boxes: Tensor, n_rays: int, step_m: float,
                    generator: torch.Generator, n_steps: int, min_views: int | None = None) -> tuple[Tensor, Tensor]:
    """The ray sampler one frame, limb, ray, step and view at a time, with the same random draws; a step is
    kept where it is foreground in at least ``min_views`` views (default all), its own view included. ``boxes``:
    (L, 2, 3), or (B, L, 2, 3) per frame.

    Returns points (B, L, R * S, 3) (zeros where not valid) and valid (B, L, R * S).
    """
    b, n_views, h, w = masks.shape
    boxes = boxes.expand(b, *boxes.shape[-3:]) if boxes.dim() == 3 else boxes
    n_limbs = boxes.shape[1]
    u = torch.rand(2, b, n_limbs, n_rays, generator=generator, device=generator.device).double()
    points = torch.zeros(b, n_limbs, n_rays * n_steps, 3, dtype=rig.dtype)
    valid = torch.zeros(b, n_limbs, n_rays * n_steps, dtype=torch.bool)
    for f in range(b):
        own = [masks[f, v].clone() for v in range(n_views)]
        for v in range(n_views):
            hh, ww = rig.sizes[v]
            own[v][hh:, :] = False
            own[v][:, ww:] = False
        for lb in range(n_limbs):
            for r in range(n_rays):
                view = min(int(float(u[0, f, lb, r]) * n_views), n_views - 1)
                fg = own[view].flatten().nonzero()[:, 0].tolist()
                if not fg:
                    continue
                pix = fg[min(int(float(u[1, f, lb, r]) * len(fg)), len(fg) - 1)]
                pixel = torch.tensor([[pix % w, pix // w]], dtype=rig.dtype)
                origin, direction, ok = rig.rays(torch.tensor([view]), pixel, return_valid=True)
                if not bool(ok[0]):
                    continue
                o, d = origin[0], direction[0]
                near, far, hit = ray_box_faces(o.tolist(), d.tolist(), boxes[f, lb].tolist())
                if not hit:
                    continue
                mid = 0.5 * (near + far)
                for s in range(n_steps):
                    k = (s + 1) // 2 if s % 2 else -(s // 2)
                    t = mid + k * step_m
                    if not near <= t <= far:
                        continue
                    p = o + t * d
                    seen = sum(pixel_lookup(rig, own[vv], vv, p) for vv in range(n_views))
                    if seen >= (n_views if min_views is None else min_views):
                        points[f, lb, r * n_steps + s] = p
                        valid[f, lb, r * n_steps + s] = True
    return points, valid


def visual_hull_loop(masks: Tensor, rig: CameraRig, box: Tensor, voxel_m: float, min_views: int | None = None
                     ) -> Tensor:
    """(B, X, Y, Z) occupancy, voxel by voxel and view by view (centres at min + (i + 0.5) * voxel_m): foreground
    in at least ``min_views`` views (default all)."""
    b, n_views = masks.shape[:2]
    sizes = [max(1, math.ceil(float(e) / voxel_m - 1e-6)) for e in (box[1] - box[0])]
    out = torch.zeros(b, *sizes, dtype=torch.bool)
    for f in range(b):
        for i in range(sizes[0]):
            for j in range(sizes[1]):
                for k in range(sizes[2]):
                    centre = box[0] + (torch.tensor([i, j, k], dtype=box.dtype) + 0.5) * voxel_m
                    seen = sum(pixel_lookup(rig, masks[f, v], v, centre) for v in range(n_views))
                    out[f, i, j, k] = seen >= (n_views if min_views is None else min_views)
    return out


# ---------------------------------------------------------------------- scoring, refinement, pose, training
def crop_one(image: Tensor, rig, view: int, point: Tensor, extent_m: tuple[float, float],
             size_px: tuple[int, int], mask: Tensor | None = None) -> tuple[Tensor, bool]:
    """One view's crop (C, h, w) of one point, min-max normalised, and whether the point is inside that view; with
    the view's (H, W) bool ``mask``, its crop as sampled (not normalised) as one more channel (C + 1, h, w)."""
    pixels, depth, valid = rig.project(point[None].to(rig.dtype))  # (V, 1, 2), (V, 1), (V, 1)
    u, v = (float(c) for c in pixels[view, 0])
    z = float(depth[view, 0])
    h, w = size_px
    height, width = image.shape[-2:]
    fx, fy = float(rig.K[view, 0, 0]), float(rig.K[view, 1, 1])
    grid = torch.empty(1, h, w, 2, dtype=image.dtype)
    for i in range(h):
        for j in range(w):
            du = ((j + 0.5) / w - 0.5) * extent_m[1] * fx / max(z, 1e-6)
            dv = ((i + 0.5) / h - 0.5) * extent_m[0] * fy / max(z, 1e-6)
            grid[0, i, j, 0] = (u + du + 0.5) / width * 2 - 1
            grid[0, i, j, 1] = (v + dv + 0.5) / height * 2 - 1
    crop = F.grid_sample(image[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    lo, hi = float(crop.min()), float(crop.max())
    crop = (crop - lo) / (hi - lo) if hi - lo > 1e-6 else torch.zeros_like(crop)
    if mask is not None:
        shape = F.grid_sample(mask[None, None].to(image.dtype), grid, mode="bilinear", padding_mode="border",
                              align_corners=False)[0]
        crop = torch.cat([crop, shape])
    return crop, bool(valid[view, 0])


def score_candidates_loop(det, images: Tensor, points: Tensor, valid: Tensor, appearance: str | None = None,
                          masks: Tensor | None = None) -> Tensor:
    """(B, L, N) log ratios of candidates, each cropped and scored alone (-inf where not valid).

    Args:
        det: a fitted ``Detector``.
        images: (B, V, C, H, W) float images.
        points: (B, L, N, 3) candidates; valid: (B, L, N).
        appearance: "composite" (the V crops as one vector) or "views" (each crop by the single-view pair,
            summed); default the detector's.
        masks: (B, V, H, W) bool silhouettes, for a detector whose crops hold them
            (``config.silhouette_channel``).
    """
    appearance = det.config.appearance if appearance is None else appearance
    b, n_limbs, n, _ = points.shape
    out = torch.full((b, n_limbs, n), -math.inf, dtype=torch.float32)
    for bi in range(b):
        for li in range(n_limbs):
            extent = tuple(float(e) for e in det.models.extents[li])
            limb_model, bg_model = det.models.appearance[li], det.models.background[li]
            for ni in range(n):
                if not bool(valid[bi, li, ni]):
                    continue
                crops, inside = [], True
                for vi in range(det.rig.num_views):
                    crop, ok = crop_one(images[bi, vi], det.rig, vi, points[bi, li, ni], extent,
                                        det.config.crop_size_px, None if masks is None else masks[bi, vi])
                    crops.append(crop.flatten())
                    inside = inside and ok
                if inside and appearance == "views":
                    pair = det.models.view_appearance[li], det.models.view_background[li]
                    out[bi, li, ni] = sum(float(pair[0].log_likelihood(x) - pair[1].log_likelihood(x)) for x in crops)
                elif inside:
                    x = torch.cat(crops)
                    out[bi, li, ni] = float(limb_model.log_likelihood(x) - bg_model.log_likelihood(x))
    return out


def refine_loop(score, points: Tensor, scores: Tensor, step_m: float, count: int) -> tuple[Tensor, Tensor]:
    """The refinement with loops: the 27 offsets of a 3x3x3 grid step_m / 3 apart around each of the first
    ``count`` finite-scored points of every frame and limb, laid out point by point (offsets in x, y, z order),
    scored in one call, the best of each kept (the first on ties); then all sorted by score.

    Args:
        score: points (B, L, N, 3) -> (B, L, N) scores (``score_points`` with its settings).
        points: (B, L, K, 3); scores: (B, L, K).
    """
    b, n_limbs, k, _ = points.shape
    r = min(count, k)
    offsets = [(x, y, z) for x in (-1.0, 0.0, 1.0) for y in (-1.0, 0.0, 1.0) for z in (-1.0, 0.0, 1.0)]
    grid = points.new_zeros(b, n_limbs, r * 27, 3)
    for bi in range(b):
        for li in range(n_limbs):
            for ri in range(r):
                for oi, off in enumerate(offsets):
                    grid[bi, li, ri * 27 + oi] = points[bi, li, ri] + torch.tensor(off, dtype=points.dtype) * step_m / 3
    grid_scores = score(grid)  # (B, L, R*27)
    points, scores = points.clone(), scores.clone()
    for bi in range(b):
        for li in range(n_limbs):
            for ri in range(r):
                if not math.isfinite(float(scores[bi, li, ri])):
                    continue
                trial = [float(s) for s in grid_scores[bi, li, ri * 27:(ri + 1) * 27]]
                best = max(range(27), key=lambda o: (trial[o], -o))  # the first of the largest
                points[bi, li, ri], scores[bi, li, ri] = grid[bi, li, ri * 27 + best], trial[best]
    order = scores.argsort(dim=-1, descending=True, stable=True)
    return torch.gather(points, 2, order[..., None].expand(-1, -1, -1, 3)), torch.gather(scores, 2, order)


def nearest_pose_loop(query: list[float], examples: Tensor) -> int:
    """Index of the example row nearest to ``query`` (Euclidean), the first on ties, by a loop over rows."""
    best, index = math.inf, -1
    for m, row in enumerate(examples.tolist()):
        d = math.sqrt(sum((a - b) ** 2 for a, b in zip(query, row, strict=True)))
        if d < best:
            best, index = d, m
    return index


def segment_distance_one(point: Tensor, ends: Tensor) -> float:
    """Distance of one point (3,) to the segment ``ends`` (2, 3): the nearest of 20,001 points evenly along it
    (within |segment| / 40,000 of the true distance)."""
    t = torch.linspace(0, 1, 20001, dtype=point.dtype)[:, None]
    return float((point - (ends[0] + t * (ends[1] - ends[0]))).norm(dim=-1).min())


def hidden_views_loop(occupied: Tensor, origin: Tensor, voxel_m: float, centers: Tensor, points: Tensor,
                      clearance_m: float, reach_m: float) -> Tensor:
    """``carving.hidden_views`` one point, view and sample at a time: (B, N, V) bool for (B, N, 3) points against
    the (B, X, Y, Z) occupancy of a grid from ``origin``."""
    b, n, _ = points.shape
    step = voxel_m / 2
    count = max(1, int((reach_m - clearance_m) / step) + 1)
    out = torch.zeros(b, n, centers.shape[0], dtype=torch.bool)
    for f in range(b):
        for i in range(n):
            p = points[f, i].double()
            for v in range(centers.shape[0]):
                towards = centers[v].double() - p
                length = float(towards.norm())
                for s in range(count):
                    d = clearance_m + step * s
                    if d >= length:
                        continue
                    q = p + towards / length * d
                    ijk = [math.floor((float(q[a]) - float(origin[a])) / voxel_m) for a in range(3)]
                    if all(0 <= ijk[a] < occupied.shape[1 + a] for a in range(3)) and bool(occupied[(f, *ijk)]):
                        out[f, i, v] = True
                        break
    return out


def apart_twins_loop(points: Tensor, scores: Tensor, pairs: list[tuple[int, int]], radius_m: float) -> Tensor:
    """``scoring.apart_twins`` with loops: for each frame and twin pair (a, b), proposal k of a is scored
    s_a[k] - (max_j s_b[j] - room(k)), room(k) the largest of b's scores at least radius_m from a_k and of b's
    lowest finite score (and the mirror for b); unchanged where the twin has no finite score."""
    out = scores.clone()
    for bi in range(scores.shape[0]):
        for a, b in pairs:
            for me, twin in ((a, b), (b, a)):
                other = [float(s) for s in scores[bi, twin]]
                if not any(math.isfinite(s) for s in other):
                    continue
                low = min(s for s in other if math.isfinite(s))
                for k in range(scores.shape[2]):
                    room = max([low] + [t for j, t in enumerate(other)
                                        if float((points[bi, me, k] - points[bi, twin, j]).norm()) >= radius_m])
                    out[bi, me, k] = float(scores[bi, me, k]) - (max(other) - room)
    return out


def support_first_loop(points: Tensor, scores: Tensor, radius_m: float, temperature: float) -> Tensor:
    """``scoring.support_first`` with loops: each proposal's support T log sum exp(s_j / T) over the finite proposals
    within radius_m (itself included), in float64; the first best-supported one names the mode; proposals outside it
    (not within radius_m of it) scoring at or above the mode members' best drop to the next value below that best in
    the scores' dtype."""
    out = scores.clone()
    for bi in range(scores.shape[0]):
        for li in range(scores.shape[1]):
            s, p = scores[bi, li], points[bi, li]
            finite = [k for k in range(len(s)) if math.isfinite(float(s[k]))]
            if not finite:
                continue

            def near(i: int, j: int, p: Tensor = p) -> bool:
                return float((p[i] - p[j]).norm()) < radius_m

            support = {i: temperature * math.log(sum(math.exp(float(s[j]) / temperature - float(s[i]) / temperature)
                                                     for j in finite if near(i, j))) + float(s[i]) for i in finite}
            mode = max(finite, key=lambda i: (support[i], -i))
            members = [j for j in finite if near(mode, j)]
            peak = s[max(members, key=lambda j: float(s[j]))]
            below = torch.nextafter(peak, peak.new_tensor(-math.inf))  # in the scores' dtype
            for k in finite:
                if k not in members and s[k] > below:
                    out[bi, li, k] = below
    return out
