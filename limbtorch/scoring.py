"""Candidate scoring for all limbs at once: crops around 3D points, then each limb's log likelihood ratio; and
the refinement below the search step.

``score_points`` is the tracker's local evidence as much as the detector's: any (B, L, N, 3) limb centres, each
limb's crops scored by its own (limb, background) eigen pair in one matmul per view (``eigen.RatioBank``).

References:
    Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models, 2004
    (Sec. 4, Eq. 9: the likelihood ratio; Sec. 6: finer search around the best candidates).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch._check import (
    check_count,
    check_floating,
    check_positive,
    check_shape,
    check_tensor,
    check_unit_range,
)
from limbtorch._scoring import OCCLUSION_CLEARANCE_M, ScoringModels, score_unchecked
from limbtorch.cameras import CameraRig
from limbtorch.carving import Hull, foreground_views

__all__ = ["OCCLUSION_CLEARANCE_M", "ScoringModels", "apart_twins", "clear_of", "joint_first", "keep_sides",
           "off_silhouette", "refine_points", "rule_out", "score_points", "select_top", "sort_by_score",
           "support_first"]




def score_points(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, valid: Tensor | None = None,
                 *, crop_size_px: tuple[int, int], chunk_points: int = 1024, return_views: bool = False,
                 masks: Tensor | None = None, in_image: bool = False, occluders: Hull | None = None,
                 appearance: str = "composite", silhouettes: Tensor | None = None) -> Tensor | tuple[Tensor, Tensor]:
    """Every limb's log likelihood ratio at its own 3D points.

    Args:
        images: (B, V, C, H, W) float images in [0, 1] (``crops.to_float_images``), (H, W) = the rig's.
        rig: the V cameras.
        models: L limbs' ratio bank and crop extents (``LimbModels``).
        points: (B, L, N, 3) limb centres, world frame, metres.
        valid: optional (B, L, N) bool; points not valid score -inf.
        crop_size_px: (h, w) samples of each view's crop (the models' D = V * C * h * w).
        chunk_points: points per crop-sampling call on the CPU.
        return_views: also return the crop vectors.
        masks: optional (B, V, H, W) bool silhouettes: each point is then scored on the views that see it on
            their silhouette (``carving.foreground_views``) alone, by the exact marginal of both eigen models'
            Gaussians over those views (``EigenModel.marginal_log_likelihood``); views it misses are missing
            data, not evidence. Without masks every view counts (the paper).
        in_image: without masks, score each point on the views whose own image it falls in (the crop's centre,
            ``CameraRig.project``), the others missing data: a k-of-V search's candidates, seen by some views
            only. The same as masks of every camera's own pixels (``CameraRig.own_pixels``; but for a point that
            projects exactly onto an image's far edge), without projecting twice. False: a point outside some view
            scores -inf.
        occluders: optional (B, X, Y, Z) hull of the person (``carving.visual_hull``): the views in which a point
            is hidden behind it (``carving.hidden_views``, beyond ``OCCLUSION_CLEARANCE_M``) are missing data too
            (the paper's suggested self-occlusion reasoning); a point hidden in every view it is seen in is scored
            on those views all the same.
        appearance: "composite" (the paper's multi-view vector, missing views by the exact marginal) or "views"
            (each view's crop scored by the limb's single-view pair, ``models.view_ratio``, and the log ratios of the
            views that count summed: independent views, so a missing view simply drops out).
        silhouettes: (B, V, H, W) bool, for models fitted with the silhouette channel
            (``DetectorConfig.silhouette_channel``): each view's crop also holds its silhouette's
            (``crops.extract_crops``).

    Returns:
        (B, L, N) log ratio, -inf where not valid, outside some view (without masks or ``in_image``), outside
        every view (``in_image``) or on no silhouette (with masks); with ``return_views`` also the crops
        (V, B, L, N, D / V), view by view.
    """
    _check_scoring(images, rig, models, points, valid, masks, in_image)
    if occluders is not None and not isinstance(occluders, Hull):
        raise TypeError(f"occluders: expected a Hull (carving.visual_hull) or None, got {type(occluders).__name__}")
    _check_appearance(appearance, models)
    scores, views = score_unchecked(images, rig, models, points.to(rig.dtype), valid, crop_size_px, chunk_points,
                                    masks, occluders, appearance, silhouettes, in_image)
    return (scores, views) if return_views else scores


def _check_scoring(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, valid: Tensor | None,
                   masks: Tensor | None, in_image: object = False) -> None:
    """The checks of ``score_points``."""
    _check_in_image(in_image, masks)
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    for name in ("ratio", "extents", "appearance", "background"):
        if not hasattr(models, name):
            raise TypeError(f"models: expected fitted limb models (LimbModels: ratio, extents, appearance, "
                            f"background), got {type(models).__name__}")
    dims: dict[str, int] = {"V": rig.num_views, "L": models.extents.shape[0]}
    check_tensor(images, "images")
    check_shape(images, "B V C H W", "images", dims)
    check_unit_range(images, "images")
    check_tensor(points, "points")
    check_shape(points, "B L N 3", "points", dims)
    for name, mask, spec in (("valid", valid, "B L N"), ("masks", masks, "B V H W")):
        if mask is not None:
            check_tensor(mask, name)
            check_shape(mask, spec, name, dims)
            if mask.dtype != torch.bool:
                raise TypeError(f"{name}: expected dtype torch.bool, got {mask.dtype}")


def _check_in_image(in_image: object, masks: Tensor | None) -> None:
    """TypeError unless ``in_image`` is a bool; ValueError when it is True with masks."""
    if not isinstance(in_image, bool):
        raise TypeError(f"in_image: expected a bool, got {type(in_image).__name__}")
    if in_image and masks is not None:
        raise ValueError("in_image: expected False with masks (the views that see a point on their silhouette "
                         "already lie in their own image); pass one of the two")


def _check_appearance(appearance: object, models: ScoringModels) -> None:
    if appearance not in ("composite", "views"):
        raise ValueError(f"appearance: expected 'composite' or 'views', got {appearance!r}")
    if appearance == "views" and getattr(models, "view_ratio", None) is None:
        raise ValueError("appearance: 'views' needs single-view models (models.view_ratio), and these models have "
                         "none (fitted by an older limbtorch); use 'composite' or fit again")


def select_top(points: Tensor, scores: Tensor, views: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """The ``k`` best of each frame and limb, sorted by score.

    Args:
        points: (B, L, N, 3); scores: (B, L, N); views: (V, B, L, N, D / V) their crop vectors.

    Returns:
        points (B, L, K, 3), scores (B, L, K), views (V, B, L, K, D / V), K = min(k, N).
    """
    check_count(k, "k")
    dims = check_shape(scores, "B L N", "scores")
    check_shape(points, "B L N 3", "points", dims)
    check_shape(views, "_ B L N _", "views", dims)
    top, idx = scores.topk(min(k, scores.shape[-1]), dim=-1)  # (B, L, K)
    return _take(points, idx), top, _take_views(views, idx)


def refine_points(images: Tensor, rig: CameraRig, models: ScoringModels, points: Tensor, scores: Tensor,
                  views: Tensor, *, step_m: float, count: int, crop_size_px: tuple[int, int],
                  chunk_points: int = 1024, masks: Tensor | None = None, in_image: bool = False,
                  occluders: Hull | None = None, appearance: str = "composite", silhouettes: Tensor | None = None
                  ) -> tuple[Tensor, Tensor, Tensor]:
    """Best of a 3x3x3 grid of offsets (``step_m`` / 3 apart) around each of the first ``count`` points.

    Args:
        images, rig, models: as in ``score_points``.
        points: (B, L, K, 3) in the order to refine (by score, or the detector's ranking); scores: (B, L, K); views:
            (V, B, L, K, D / V) their crops.
        step_m: the search step, metres (the grid spans it).
        count: how many of the first points to refine (at most K).
        masks, in_image, occluders, appearance, silhouettes: as in ``score_points`` (the grid points scored on the
            views that see them).

    Returns:
        points (B, L, K, 3), scores (B, L, K) and views (V, B, L, K, D / V), sorted by score; a point whose score
        is -inf stays as it is.
    """
    check_count(count, "count", minimum=0)
    check_positive(step_m, "step_m", "a positive length in metres")
    _check_in_image(in_image, masks)
    dims = check_shape(scores, "B L K", "scores")
    check_shape(points, "B L K 3", "points", dims)
    check_shape(views, "_ B L K _", "views", dims)
    b, n_limbs, _, _ = points.shape
    r = min(count, points.shape[2])
    if r == 0:
        return points, scores, views
    s = torch.tensor([-1.0, 0.0, 1.0], device=points.device, dtype=points.dtype) * step_m / 3
    offsets = torch.stack(torch.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)  # (27, 3)
    grid = (points[:, :, :r, None] + offsets).reshape(b, n_limbs, -1, 3)  # (B, L, R*27, 3)
    alive = torch.isfinite(scores[:, :, :r])[..., None].expand(-1, -1, -1, offsets.shape[0])  # (B, L, R, 27)
    _check_appearance(appearance, models)
    grid_scores, grid_views = score_unchecked(images, rig, models, grid, alive.reshape(b, n_limbs, -1),
                                              crop_size_px, chunk_points, masks, occluders, appearance, silhouettes,
                                              in_image)
    best, arg = grid_scores.reshape(b, n_limbs, r, -1).max(-1)  # (B, L, R)
    pick = arg + torch.arange(r, device=arg.device) * offsets.shape[0]  # (B, L, R) into the R*27 grid points
    best = torch.where(torch.isfinite(scores[:, :, :r]), best, scores[:, :, :r])
    points = torch.cat([_take(grid, pick), points[:, :, r:]], 2)
    views = torch.cat([_take_views(grid_views, pick), views[:, :, :, r:]], 3)
    return sort_by_score(points, torch.cat([best, scores[:, :, r:]], 2), views)


def keep_sides(points: Tensor, scores: Tensor, *, centre: Tensor, left: Tensor, agreement: Tensor, side: Tensor,
               needed: Tensor, margin_m: float) -> Tensor:
    """Scores (B, L, N) with -inf for a left limb's candidates more than ``margin_m`` on the person's right of
    ``centre`` along ``left``, and a right limb's on the left, in the frames whose ``agreement`` reaches the limb's
    ``needed``; a limb left with no finite score keeps all its scores.

    Args:
        points: (B, L, N, 3) candidates, world frame, metres; scores: (B, L, N) their log ratios.
        centre: (B, 3) the person's reference point (the head), metres; left: (B, 3) unit, the person's left.
        agreement: (B,) how sure the left is (``pose.person_left``).
        side: (L,) +1 for a left limb, -1 for a right one, 0 for neither.
        needed: (L,) the least agreement at which each limb is placed (inf: never).
        margin_m: metres.
    """
    dims = check_shape(scores, "B L N", "scores")
    check_shape(points, "B L N 3", "points", dims)
    for name, value, shape in (("centre", centre, "B 3"), ("left", left, "B 3"), ("agreement", agreement, "B"),
                               ("side", side, "L"), ("needed", needed, "L")):
        check_shape(value, shape, name, dims)
    lateral = ((points - centre[:, None, None]) * left[:, None, None]).sum(-1)  # (B, L, N) metres, + = left
    placed = agreement[:, None] >= needed  # (B, L)
    return rule_out(scores, (side[:, None] * lateral < -margin_m) & placed[..., None])


def rule_out(scores: Tensor, drop: Tensor) -> Tensor:
    """Scores (B, L, N) with -inf where ``drop`` (B, L, N) bool; a frame's limb that would have no finite score left
    keeps all its scores (a rule never empties a limb)."""
    kept = torch.where(drop, -torch.inf, scores)
    return torch.where(torch.isfinite(kept).any(-1, keepdim=True), kept, scores)


def apart_twins(points: Tensor, scores: Tensor, pairs: list[tuple[int, int]], radius_m: float) -> Tensor:
    """Scores (B, L, K) of twin limbs (a left limb and its right twin) that keep them apart: two limbs do not lie
    within ``radius_m`` of each other (their points (B, L, K, 3), metres).

    For each pair (a, b) the two limbs' proposals form a joint model: the score of a pair of proposals is the sum
    of their log ratios, pairs closer than ``radius_m`` ruled out; a proposal may also go with the twin's
    lowest-scoring proposal (the twin then lies elsewhere, no better than its K-th). Proposal k of limb a is
    re-scored by its max-marginal on a's scale, the best joint score it is part of less the twin's best log ratio:
    ``scores[a, k] - (max_j scores[b, j] - max(max_{j apart from a_k} scores[b, j], min_j scores[b, j]))``, and the
    mirror for b. Scores never rise; a proposal whose twin's best lies apart from it keeps its log ratio; where the
    best pair is two of the K proposals, each limb's best re-scored proposal is its member of that pair. The rule
    cannot part twins whose proposals all lie within ``radius_m`` of each other (the lowest then wins), nor a twin
    with a single finite proposal (its lowest is its best). Limbs outside ``pairs``, a limb whose twin has no
    finite score, and -inf scores are left as they are. All pairs at once: no limb may be in two.

    Args:
        points: (B, L, K, 3) proposals' points, world frame, metres; scores: (B, L, K) their log ratios (-inf:
            not valid).
        pairs: (a, b) indices of two different limbs, for each twin pair.
        radius_m: the least distance between two twins' points, metres (> 0).

    Returns:
        (B, L, K) scores, not sorted (``sort_by_score``).
    """
    check_positive(radius_m, "radius_m", "a positive distance in metres")
    dims = check_shape(scores, "B L K", "scores")
    check_shape(points, "B L K 3", "points", dims)
    seen: set[int] = set()
    for a, b in pairs:
        if a == b or not (0 <= a < dims["L"] and 0 <= b < dims["L"]) or {a, b} & seen:
            raise ValueError(f"pairs: expected two different limb indices in [0, {dims['L']}), each in one pair only, "
                             f"got {(a, b)}")
        seen |= {a, b}
    out = scores.clone()
    if not pairs or dims["K"] == 0:
        return out
    # Each pair both ways round, (2P,): limb ``me`` re-scored against its twin.
    me = torch.tensor([a for a, _ in pairs] + [b for _, b in pairs], device=scores.device)
    twin = torch.tensor([b for _, b in pairs] + [a for a, _ in pairs], device=scores.device)
    room = (points[:, me, :, None] - points[:, twin, None, :]).norm(dim=-1) >= radius_m  # (B, 2P, K, K)
    own, other = scores[:, me], scores[:, twin]  # (B, 2P, K) each
    lowest = torch.where(torch.isfinite(other), other, math.inf).amin(-1, keepdim=True)  # (B, 2P, 1)
    beside = torch.where(room, other[:, :, None, :], -math.inf).amax(-1)  # (B, 2P, K) the twin's best apart
    loss = other.amax(-1, keepdim=True) - torch.maximum(beside, lowest)  # >= 0 where the twin has any
    out[:, me] = torch.where(torch.isfinite(lowest), own - loss, own)
    return out


def clear_of(points: Tensor, scores: Tensor, pairs: list[tuple[int, int, float]]) -> Tensor:
    """Scores (B, L, K) that put a limb's best proposal clear of another limb's best first: for each (a, b, r), limb
    a's proposals within ``r`` metres of limb b's best proposal (the first of its highest scores) that score at or
    above a's best proposal clear of it drop to just below that one (``nextafter``: several may then share that
    value). Scores never rise; -inf stays -inf; a frame where b has no finite score, or a has no finite proposal
    clear of b's best, keeps a's scores. The pairs apply in order, each to the scores the ones before it left.

    Args:
        points: (B, L, K, 3) proposals' points, world frame, metres; scores: (B, L, K) (-inf: not valid).
        pairs: (a, b, radius_m): two different limb indices and the least distance of a's best from b's best.

    Returns:
        (B, L, K) scores, not sorted (``sort_by_score``).
    """
    dims = check_shape(scores, "B L K", "scores")
    check_shape(points, "B L K 3", "points", dims)
    for pair in pairs:
        if not isinstance(pair, (tuple, list)) or len(pair) != 3 or not all(
                isinstance(i, int) and not isinstance(i, bool) for i in pair[:2]):
            raise ValueError(f"pairs: expected (a, b, radius_m) with int limb indices a and b, got {pair!r}")
        a, b, radius = pair
        if a == b or not (0 <= a < dims["L"] and 0 <= b < dims["L"]):
            raise ValueError(f"pairs: expected two different limb indices in [0, {dims['L']}), got {(a, b)}")
        check_positive(radius, "pairs", "radii that are positive distances in metres")
    out = scores.clone()
    if dims["K"] == 0:
        return out
    for a, b, radius in pairs:
        reference = out[:, b].argmax(-1)  # (B,) b's best (the first of equal ones)
        there = torch.gather(points[:, b], 1, reference[:, None, None].expand(-1, 1, 3))  # (B, 1, 3)
        near = (points[:, a] - there).norm(dim=-1) < radius  # (B, K)
        own = out[:, a]
        clear = torch.where(near, -math.inf, own).amax(-1, keepdim=True)  # (B, 1) a's best clear of b's best
        lowered = torch.where(near & (own >= clear), torch.nextafter(clear, own.new_tensor(-math.inf)), own)
        applies = torch.isfinite(clear) & torch.isfinite(out[:, b].amax(-1, keepdim=True))
        out[:, a] = torch.where(applies, lowered, own)
    return out


def off_silhouette(points: Tensor, axes: Tensor, scores: Tensor, masks: Tensor, rig: CameraRig, half_lengths: Tensor,
                   cost_per_view: float, *, samples: int = 8) -> Tensor:
    """Scores (B, L, K) less what the proposals' whole limbs miss of the silhouettes: each view whose image holds a
    proposal's centre costs ``cost_per_view`` times the share of the limb's segment (its centre -+ half its length
    along its axis, ``samples`` points end to end) that falls off that view's silhouette (``carving.foreground_views``:
    a segment point outside the image counts as off). A view that does not see the centre does not count (with k of
    V views a candidate is scored on the images it falls in). Scores never rise; -inf stays -inf.

    Args:
        points: (B, L, K, 3) proposals' centres, world frame, metres; axes: (B, L, K, 3) their unit axes
            (``Proposals.axis``); scores: (B, L, K) (-inf: not valid).
        masks: (B, V, H, W) bool silhouettes; rig: the V cameras.
        half_lengths: (L,) float, each limb's centre-to-end distance, metres (half its training length).
        cost_per_view: log-ratio units a view takes from a proposal whose segment misses its silhouette entirely.
        samples: points per segment, at least 2.

    Returns:
        (B, L, K) scores, not sorted (``sort_by_score``).
    """
    dims = check_shape(scores, "B L K", "scores")
    check_shape(points, "B L K 3", "points", dims)
    check_shape(axes, "B L K 3", "axes", dims)
    check_shape(masks, f"B {rig.num_views} _ _", "masks", dims)
    check_shape(half_lengths, "L", "half_lengths", dims)
    check_floating(half_lengths, "half_lengths")
    check_positive(cost_per_view, "cost_per_view", "a positive finite cost in log-ratio units")
    check_count(samples, "samples")
    if samples < 2:
        raise ValueError(f"samples: expected at least 2 points per segment (its two ends), got {samples}")
    if scores.numel() == 0:
        return scores.clone()
    t = torch.linspace(-1.0, 1.0, samples, dtype=points.dtype, device=points.device)[:, None]  # (S, 1)
    reach = half_lengths.to(points)[:, None, None, None] * axes[..., None, :]  # (B, L, K, 1, 3)
    on = foreground_views(masks, rig, points[..., None, :] + t * reach)  # (B, L, K, S, V)
    off = 1.0 - on.to(scores.dtype).mean(-2)  # (B, L, K, V) each view's share off its silhouette
    b, n_limbs, k = dims["B"], dims["L"], dims["K"]
    seen = rig.project(points.reshape(b, -1, 3).to(device=rig.device, dtype=rig.dtype))[2]  # (B, V, L K)
    seen = seen.reshape(b, -1, n_limbs, k).permute(0, 2, 3, 1)  # (B, L, K, V) the views whose image holds the centre
    return scores - cost_per_view * torch.where(seen, off, 0.0).sum(-1)


def joint_first(points: Tensor, axes: Tensor, scores: Tensor, pairs: list[tuple[int, int, float, float]],
                sigma_m: float) -> Tensor:
    """Scores (B, L, K) that put first, for each two limbs meeting at a joint, the two proposals that agree best on
    where it is: for each (a, b, r_a, r_b), a's proposal i and b's proposal j maximising
    ``scores[a, i] + scores[b, j] - d_ij^2 / (2 sigma_m^2)``, d_ij the distance between the joint as a places it
    (its point + r_a along its axis: a's distal end) and as b places it (its point - r_b along its axis: b's
    proximal end). a's proposals scoring at or above i drop to just below it (``nextafter``: several may then share
    that value), the same for b's and j. Scores never rise; -inf stays -inf; a frame where a or b has no finite
    score keeps both limbs' scores. No limb may be in two pairs.

    Args:
        points: (B, L, K, 3) proposals' centres, world frame, metres; axes: (B, L, K, 3) their unit axes, proximal
            to distal (``Proposals.axis``); scores: (B, L, K) (-inf: not valid).
        pairs: (a, b, r_a, r_b) from ``body.joint_pairs``: two limb indices and each one's centre-to-joint distance.
        sigma_m: the spread of the joint's two placements, metres.

    Returns:
        (B, L, K) scores, not sorted (``sort_by_score``).
    """
    dims = check_shape(scores, "B L K", "scores")
    check_shape(points, "B L K 3", "points", dims)
    check_shape(axes, "B L K 3", "axes", dims)
    check_positive(sigma_m, "sigma_m", "a positive finite distance in metres")
    seen: set[int] = set()
    for pair in pairs:
        if not isinstance(pair, (tuple, list)) or len(pair) != 4 or not all(
                isinstance(i, int) and not isinstance(i, bool) for i in pair[:2]):
            raise ValueError(f"pairs: expected (a, b, r_a, r_b) with int limb indices a and b, got {pair!r}")
        a, b, r_a, r_b = pair
        if a == b or not (0 <= a < dims["L"] and 0 <= b < dims["L"]) or {a, b} & seen:
            raise ValueError(f"pairs: expected two different limb indices in [0, {dims['L']}), each in one pair only, "
                             f"got {(a, b)}")
        seen |= {a, b}
        check_positive(r_a, "pairs", "centre-to-joint distances that are positive lengths in metres")
        check_positive(r_b, "pairs", "centre-to-joint distances that are positive lengths in metres")
    out = scores.clone()
    if dims["K"] == 0 or not pairs:
        return out
    first = torch.tensor([a for a, *_ in pairs], device=scores.device)  # (P,) the pairs' limbs, all pairs at once
    second = torch.tensor([b for _, b, *_ in pairs], device=scores.device)
    reach = points.new_tensor([[r_a, r_b] for *_, r_a, r_b in pairs])[:, :, None, None]  # (P, 2, 1, 1)
    at_a = points[:, first] + reach[:, 0] * axes[:, first]  # (B, P, K, 3) the joint as each of a's proposals places it
    at_b = points[:, second] - reach[:, 1] * axes[:, second]
    apart = torch.cdist(at_a, at_b).square().to(scores.dtype)  # (B, P, K, K)
    total = scores[:, first, :, None] + scores[:, second, None, :] - apart / (2 * sigma_m ** 2)
    total = torch.where(torch.isfinite(total), total, -math.inf)  # an invalid proposal's NaN point counts as none
    flat = total.flatten(2)  # (B, P, K K)
    best = flat.argmax(-1, keepdim=True)  # (B, P, 1) the first of equal pairs
    applies = torch.isfinite(flat.gather(2, best))  # (B, P, 1) a finite pair exists
    for limbs, pick in ((first, best // dims["K"]), (second, best % dims["K"])):
        own = scores[:, limbs]  # (B, P, K)
        chosen = torch.gather(own, 2, pick)  # (B, P, 1)
        lowered = torch.where(own >= chosen, torch.nextafter(chosen, own.new_tensor(-math.inf)), own)
        out[:, limbs] = torch.where(applies, lowered.scatter(2, pick, chosen), own)
    return out


def support_first(points: Tensor, scores: Tensor, radius_m: float, temperature: float) -> Tensor:
    """Scores (B, L, K) that put each limb's best-supported place first: its best proposal, not a lone spike's.

    A proposal's support is the tempered likelihood mass of the proposals within ``radius_m`` of it (itself
    included), on the log-ratio scale: ``T log sum_j exp(scores_j / T)`` over those neighbours, T = ``temperature``
    (at least its own score; an isolated proposal's is its score). The best-supported proposal (the first, on ties)
    names the place; its members (the proposals within ``radius_m`` of it) keep their scores, and every other
    proposal scoring at or above the members' best is lowered to just below it (``nextafter``: several may then
    share that value). Scores never rise; -inf stays -inf; a limb whose best proposal also has the most support keeps
    its scores (up to ties). Memory: (B, L, K, K) pairs (K is the detector's top-K).

    Args:
        points: (B, L, K, 3) proposals' points, world frame, metres; scores: (B, L, K) (-inf: not valid).
        radius_m: the place's radius, metres (> 0).
        temperature: T, log-ratio units (> 0): the larger, the more a place's weaker proposals count.

    Returns:
        (B, L, K) scores, not sorted (``sort_by_score``).
    """
    check_positive(radius_m, "radius_m", "a positive distance in metres")
    check_positive(temperature, "temperature", "a positive temperature in log-ratio units")
    dims = check_shape(scores, "B L K", "scores")
    check_shape(points, "B L K 3", "points", dims)
    if dims["K"] == 0:
        return scores.clone()
    finite = torch.isfinite(scores)
    near = torch.cdist(points, points, compute_mode="donot_use_mm_for_euclid_dist") < radius_m  # (B, L, K, K)
    tempered = torch.where(near & finite[:, :, None, :], scores[:, :, None, :] / temperature, -math.inf)  # (B,L,K,K)
    support = torch.where(finite, temperature * torch.logsumexp(tempered, -1), -math.inf)  # (B, L, K)
    mode = support.argmax(-1, keepdim=True)  # (B, L, 1)
    member = torch.gather(near, 2, mode[..., None].expand(-1, -1, -1, near.shape[-1]))[:, :, 0] & finite  # (B,L,K)
    peak = torch.where(member, scores, -math.inf).amax(-1, keepdim=True)  # (B, L, 1) the place's best
    below = torch.nextafter(peak, peak.new_tensor(-math.inf))  # (B, L, 1)
    return torch.where(member | ~finite, scores, torch.minimum(scores, below))


def sort_by_score(points: Tensor, scores: Tensor, views: Tensor, key: Tensor | None = None
                  ) -> tuple[Tensor, Tensor, Tensor]:
    """Points (B, L, K, 3), scores (B, L, K) and crop vectors (V, B, L, K, D / V) sorted by score (or by ``key``
    (B, L, K), the scores kept as they are), descending; equal keys keep their order."""
    if key is not None:
        check_shape(key, "B L K", "key", check_shape(scores, "B L K", "scores"))
    order = (scores if key is None else key).argsort(dim=-1, descending=True, stable=True)  # (B, L, K)
    return _take(points, order), torch.gather(scores, 2, order), _take_views(views, order)


def _take(points: Tensor, idx: Tensor) -> Tensor:
    """points (B, L, N, 3) at idx (B, L, K) -> (B, L, K, 3)."""
    return torch.gather(points, 2, idx[..., None].expand(-1, -1, -1, points.shape[-1]))


def _take_views(views: Tensor, idx: Tensor) -> Tensor:
    """Crop vectors (V, B, L, N, D / V) at idx (B, L, K) -> (V, B, L, K, D / V)."""
    return torch.gather(views, 3, idx[None, ..., None].expand(views.shape[0], -1, -1, -1, views.shape[-1]))
