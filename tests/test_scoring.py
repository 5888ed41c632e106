"""Tests for limbtorch.scoring: batched scores against a per-candidate loop, the top-K selection and the
refinement against a brute-force search."""

from __future__ import annotations

import math

import pytest
import torch

import limbtorch as lt
from limbtorch.carving import pick_valid, sample_candidates
from limbtorch.scoring import (
    OCCLUSION_CLEARANCE_M,
    apart_twins,
    keep_sides,
    refine_points,
    score_points,
    select_top,
    support_first,
)
from tests import reference
from tests.conftest import SMALL_TRAIN as _TRAIN
from tests.conftest import assert_close


def _candidates(capture, detector, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    masks = capture.true_masks([_TRAIN])
    cand = sample_candidates(masks, detector.rig, detector.models.boxes, 200, 0.05, g)
    return pick_valid(cand.points, cand.valid, n, g)  # (1, L, n, 3), (1, L, n)


@pytest.mark.parametrize("fitted", ["detector", "silhouette_detector"])
def test_batched_scores_equal_candidate_loop(capture, fitted, request):
    detector = request.getfixturevalue(fitted)  # crops of the image alone, and with the silhouette channel
    frames = capture.frames([_TRAIN])
    images = lt.crops.to_float_images(frames)
    g = torch.Generator().manual_seed(0)
    masks = capture.true_masks([_TRAIN])
    cand = lt.carving.sample_candidates(masks, detector.rig, detector.models.boxes, 200, 0.05, g)
    points, valid = pick_valid(cand.points, cand.valid, 5, g)
    for appearance in ("composite", "views"):
        sil = masks if detector.config.silhouette_channel else None
        batched = score_points(images, detector.rig, detector.models, points, valid,
                               crop_size_px=detector.config.crop_size_px, appearance=appearance, silhouettes=sil)
        looped = reference.score_candidates_loop(detector, images, points, valid, appearance, sil)
        assert torch.equal(torch.isfinite(batched), torch.isfinite(looped)) and torch.isfinite(looped).any()
        ok = torch.isfinite(looped)
        torch.testing.assert_close(batched[ok].float(), looped[ok], rtol=1e-4, atol=0.5)


def test_score_points_views_and_validity(capture, detector):
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 6)
    size = detector.config.crop_size_px
    crop = dict(crop_size_px=size, silhouettes=sil)  # the crops' size and silhouette channel
    scores, views = score_points(images, detector.rig, detector.models, points, valid, **crop,
                                 return_views=True)
    assert scores.shape == valid.shape and views.shape == (4, *valid.shape, size[0] * size[1])
    assert (scores[~valid] == -math.inf).all() and torch.isfinite(scores[valid]).all()
    everywhere = score_points(images, detector.rig, detector.models, points, **crop)
    assert torch.equal(everywhere[valid], scores[valid])  # valid only masks
    with pytest.raises(ValueError, match="points"):
        score_points(images, detector.rig, detector.models, points[:, :3], **crop)
    with pytest.raises(ValueError, match="valid"):
        score_points(images, detector.rig, detector.models, points, valid[..., :2], **crop)
    with pytest.raises(TypeError, match="points"):
        score_points(images, detector.rig, detector.models, points.numpy(), **crop)
    with pytest.raises(ValueError, match="crop_size_px"):
        score_points(images, detector.rig, detector.models, points, crop_size_px=(4, 4))


def test_the_silhouette_channel_needs_the_silhouettes(capture, detector, silhouette_detector):
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN])
    points, valid = _candidates(capture, detector, 6)
    size = silhouette_detector.config.crop_size_px
    models = silhouette_detector.models
    scores, views = score_points(images, detector.rig, models, points, valid, crop_size_px=size, silhouettes=sil,
                                 return_views=True)
    assert views.shape == (4, *valid.shape, 2 * size[0] * size[1]) and torch.isfinite(scores[valid]).all()
    with pytest.raises(ValueError, match="silhouettes: these models were fitted with"):
        score_points(images, detector.rig, models, points, crop_size_px=size)
    with pytest.raises(ValueError, match="silhouettes: these models were fitted without"):
        score_points(images, detector.rig, detector.models, points, crop_size_px=size, silhouettes=sil)


def test_select_top_sorts_and_keeps_the_views():
    g = torch.Generator().manual_seed(1)
    scores = torch.randn(2, 3, 9, generator=g)
    scores[0, 1, 4] = -math.inf
    points = torch.randn(2, 3, 9, 3, generator=g)
    views = torch.randn(4, 2, 3, 9, 5, generator=g)
    p, s, v = select_top(points, scores, views, 4)
    order = scores.argsort(-1, descending=True)[..., :4]  # (B, L, 4)
    for b in range(2):
        for limb in range(3):
            idx = order[b, limb]
            assert torch.equal(s[b, limb], scores[b, limb, idx]) and torch.equal(p[b, limb], points[b, limb, idx])
            assert torch.equal(v[:, b, limb], views[:, b, limb, idx])
    assert select_top(points, scores, views, 20)[1].shape == (2, 3, 9)  # K = min(k, N)


def test_refine_points_matches_a_brute_force_search(capture, detector):
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 6, seed=3)
    size, step = detector.config.crop_size_px, 0.06
    crop = dict(crop_size_px=size, silhouettes=sil)  # the crops' size and silhouette channel
    scores, views = score_points(images, detector.rig, detector.models, points, valid, **crop,
                                 return_views=True)
    points, scores, views = select_top(points, scores, views, 6)
    got_p, got_s, _ = refine_points(images, detector.rig, detector.models, points, scores, views, step_m=step,
                                    count=2, **crop)
    want_p, want_s = reference.refine_loop(lambda p: score_points(images, detector.rig, detector.models, p,
                                                                  **crop),
                                           points, scores, step, 2)
    assert torch.equal(got_s, want_s) and torch.equal(got_p[torch.isfinite(got_s)], want_p[torch.isfinite(want_s)])
    assert (got_s[..., :-1] >= got_s[..., 1:]).all()


def test_scoring_refuses_bad_input(capture, detector):
    # Found in review: these had failed deep inside (AttributeError, reshape and topk errors) or been accepted.
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 4)
    size = detector.config.crop_size_px
    crop = dict(crop_size_px=size, silhouettes=sil)  # the crops' size and silhouette channel
    rig, models = detector.rig, detector.models
    with pytest.raises(ValueError, match="images"):
        score_points(images[0], rig, models, points, **crop)
    with pytest.raises(ValueError, match="images"):
        score_points(images * 255, rig, models, points, **crop)
    with pytest.raises(TypeError, match="rig"):
        score_points(images, "rig", models, points, **crop)
    with pytest.raises(TypeError, match="models"):
        score_points(images, rig, None, points, **crop)
    with pytest.raises(TypeError, match="valid"):
        score_points(images, rig, models, points, valid.float(), **crop)
    with pytest.raises(ValueError, match="masks"):
        score_points(images, rig, models, points, **crop, masks=torch.ones(1, 4, 9, 9, dtype=torch.bool))
    scores, views = score_points(images, rig, models, points, valid, **crop, return_views=True)
    with pytest.raises(ValueError, match="k"):
        select_top(points, scores, views, 0)
    with pytest.raises(ValueError, match="points"):
        select_top(points[:, :, :2], scores, views, 2)
    with pytest.raises(ValueError, match="count"):
        refine_points(images, rig, models, points, scores, views, step_m=0.05, count=-2, **crop)
    with pytest.raises(ValueError, match="step_m"):
        refine_points(images, rig, models, points, scores, views, step_m=math.nan, count=2, **crop)
    # the crops are sampled without crop_views' checks: the crop size and chunk are still checked, naming them
    for bad in ((1, size[1]), (size[0] * size[1], 1), "88", None):
        with pytest.raises(ValueError, match="crop_size_px"):
            score_points(images, rig, models, points, crop_size_px=bad, silhouettes=sil)
        with pytest.raises(ValueError, match="crop_size_px"):
            refine_points(images, rig, models, points, scores, views, step_m=0.05, count=2, crop_size_px=bad,
                          silhouettes=sil)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="chunk_points"):
            score_points(images, rig, models, points, **crop, chunk_points=bad)
    # and the images' size, views and dtype (found in review: these had gone with crop_views' checks)
    half = images[..., ::2, ::2].contiguous()
    with pytest.raises(ValueError, match="images"):
        score_points(half, rig, models, points, **crop)
    with pytest.raises(ValueError, match="images"):
        refine_points(half, rig, models, points, scores, views, step_m=0.05, count=2, **crop)
    with pytest.raises(ValueError, match="images"):
        refine_points(images[:, :3], rig, models, points, scores, views, step_m=0.05, count=2, **crop)
    with pytest.raises(TypeError, match="images"):
        refine_points((images * 255).to(torch.uint8), rig, models, points, scores, views, step_m=0.05, count=2, **crop)
    refined = refine_points(images, rig, models, points.float(), scores, views, step_m=0.05, count=2, **crop)
    assert refined[0].dtype == torch.float32 and torch.isfinite(refined[1]).any()  # scored in the rig's dtype
    same = refine_points(images, rig, models, points, scores, views, step_m=0.05, count=0, **crop)
    assert same[1] is scores  # nothing to refine


def test_score_points_with_masks_scores_missing_views_by_the_marginal(capture, detector):
    # A view whose silhouette misses a point is missing data: that point's score is the marginal log ratio over
    # the views that see it; points every view sees keep the all-views score.
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 6, seed=2)
    masks = capture.true_masks([_TRAIN])
    masks[:, 1, : masks.shape[-2] // 2] = False  # view 1 loses its top half (the head and arms)
    size = detector.config.crop_size_px
    crop = dict(crop_size_px=size, silhouettes=sil)  # the crops' size and silhouette channel
    plain, views = score_points(images, detector.rig, detector.models, points, valid, **crop,
                                return_views=True)
    marginal = score_points(images, detector.rig, detector.models, points, valid, **crop, masks=masks)
    seen = lt.carving.foreground_views(masks, detector.rig, points)  # (B, L, N, V)
    full, partial = valid & seen.all(-1), valid & seen.any(-1) & ~seen.all(-1)
    assert partial.any() and full.any()
    assert torch.equal(marginal[full], plain[full])
    for b, limb, n in partial.nonzero().tolist():
        x = views[:, b, limb, n].flatten()[None]  # (1, D)
        obs = seen[b, limb, n][None]
        want = (detector.models.appearance[limb].marginal_log_likelihood(x, obs)
                - detector.models.background[limb].marginal_log_likelihood(x, obs))
        torch.testing.assert_close(marginal[b, limb, n], want[0], rtol=1e-5, atol=1e-3)
    assert (marginal[~(valid & seen.any(-1))] == -math.inf).all()


def test_score_points_with_occluders_scores_hidden_views_by_the_marginal(capture, detector):
    # A view in which a point is hidden behind the person's hull is missing data: the marginal over the others.
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 12, seed=4)
    masks = capture.true_masks([_TRAIN])
    box = torch.tensor([[-3.0, -3.0, -0.2], [3.0, 3.0, 2.2]], dtype=detector.rig.dtype)
    hull = lt.carving.visual_hull(masks, detector.rig, box, 0.05)
    size = detector.config.crop_size_px
    crop = dict(crop_size_px=size, silhouettes=sil)  # the crops' size and silhouette channel
    plain, views = score_points(images, detector.rig, detector.models, points, valid, **crop,
                                return_views=True)
    occluded = score_points(images, detector.rig, detector.models, points, valid, **crop, occluders=hull)
    hidden = lt.carving.hidden_views(hull, detector.rig, points, clearance_m=OCCLUSION_CLEARANCE_M)  # (B, L, N, V)
    seen = torch.where(hidden.all(-1, keepdim=True), torch.ones_like(hidden), ~hidden)
    full, partial = valid & seen.all(-1), valid & ~seen.all(-1)
    assert partial.any() and full.any()
    assert torch.equal(occluded[full], plain[full])
    for b, limb, n in partial.nonzero().tolist():
        x = views[:, b, limb, n].flatten()[None]  # (1, D)
        obs = seen[b, limb, n][None]
        want = (detector.models.appearance[limb].marginal_log_likelihood(x, obs)
                - detector.models.background[limb].marginal_log_likelihood(x, obs))
        torch.testing.assert_close(occluded[b, limb, n].double(), want[0].double(), rtol=1e-5, atol=1e-3)
    with pytest.raises(TypeError, match="occluders"):
        score_points(images, detector.rig, detector.models, points, **crop, occluders=masks)


def test_view_appearance_sums_each_views_single_view_ratio(capture, detector):
    # appearance="views": each view's crop scored by the limb's single-view pair, the views that count summed.
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 6, seed=3)
    masks = capture.true_masks([_TRAIN])
    masks[:, 2, : masks.shape[-2] // 2] = False  # view 2 loses its top half: some points are seen by 3 views
    size, models = detector.config.crop_size_px, detector.models
    crop = dict(crop_size_px=size, silhouettes=sil)  # the crops' size and silhouette channel
    every, views = score_points(images, detector.rig, models, points, valid, **crop, return_views=True,
                                appearance="views")
    seen = score_points(images, detector.rig, models, points, valid, **crop, masks=masks,
                        appearance="views")
    observed = lt.carving.foreground_views(masks, detector.rig, points)  # (B, L, N, V)
    assert (valid & observed.any(-1) & ~observed.all(-1)).any()
    for b, limb, n in valid.nonzero().tolist():
        per_view = [float(models.view_appearance[limb].log_likelihood(views[v, b, limb, n])
                          - models.view_background[limb].log_likelihood(views[v, b, limb, n]))
                    for v in range(views.shape[0])]
        assert math.isclose(float(every[b, limb, n]), sum(per_view), rel_tol=1e-4, abs_tol=1e-2)
        if observed[b, limb, n].any():
            want = sum(r for r, o in zip(per_view, observed[b, limb, n].tolist(), strict=True) if o)
            assert math.isclose(float(seen[b, limb, n]), want, rel_tol=1e-4, abs_tol=1e-2)
    with pytest.raises(ValueError, match="appearance"):
        score_points(images, detector.rig, models, points, **crop, appearance="camera")


@pytest.mark.parametrize("appearance", ["views", "composite"])
def test_in_image_scores_as_masks_of_every_cameras_own_pixels(capture, detector, appearance):
    # in_image=True (the k-of-V detector's rule) scores each point on the views whose image it falls in, as masks
    # of each camera's own pixels do, from the crops' own projection; points outside some view are in the test.
    images = lt.crops.to_float_images(capture.frames([_TRAIN]))
    sil = capture.true_masks([_TRAIN]) if detector.config.silhouette_channel else None  # the crops' channel
    points, valid = _candidates(capture, detector, 8, seed=5)
    shift = torch.linspace(0.0, 4.0, points.shape[2], dtype=points.dtype)  # up to 4 m sideways: out of some views
    points = points + torch.stack([shift, shift / 2, torch.zeros_like(shift)], -1)
    points[:, :, -1, 2] += 50.0  # overhead: in no view
    own = detector.rig.own_pixels()[None]  # (1, V, H, W)
    inside = lt.carving.foreground_views(own, detector.rig, points)  # (B, L, N, V)
    assert (valid & inside.any(-1) & ~inside.all(-1)).any() and (valid & ~inside.any(-1)).any()
    crop = dict(crop_size_px=detector.config.crop_size_px, silhouettes=sil, appearance=appearance)
    by_masks = score_points(images, detector.rig, detector.models, points, valid, **crop, masks=own)
    by_crops = score_points(images, detector.rig, detector.models, points, valid, **crop, in_image=True)
    assert torch.equal(by_crops, by_masks)
    assert torch.isfinite(by_crops[valid & inside.any(-1)]).any()
    scores, views = score_points(images, detector.rig, detector.models, points, valid, **crop, in_image=True,
                                 return_views=True)
    refine = dict(step_m=0.05, count=3, **crop)
    for x, y in zip(refine_points(images, detector.rig, detector.models, points, scores, views, **refine, masks=own),
                    refine_points(images, detector.rig, detector.models, points, scores, views, **refine,
                                  in_image=True), strict=True):
        assert torch.equal(x, y)
    with pytest.raises(ValueError, match="in_image"):
        score_points(images, detector.rig, detector.models, points, **crop, masks=own, in_image=True)
    with pytest.raises(TypeError, match="in_image"):
        score_points(images, detector.rig, detector.models, points, **crop, in_image=1)
    with pytest.raises(ValueError, match="in_image"):
        refine_points(images, detector.rig, detector.models, points, scores, views, **refine, masks=own, in_image=True)


def test_apart_twins_matches_the_loop_reference(dtype: torch.dtype, device: torch.device) -> None:
    g = torch.Generator().manual_seed(0)
    points = torch.rand(3, 4, 6, 3, generator=g, dtype=torch.float64) * 0.4  # twins often within 0.1 m
    scores = torch.randn(3, 4, 6, generator=g, dtype=torch.float64) * 10
    scores[0, 1, 4:] = -math.inf  # invalid proposals
    scores[1, 2] = -math.inf  # a twin with none valid: its pair stays as it is
    pairs = [(1, 2), (0, 3)]
    points, scores = points.to(device, dtype), scores.to(device, dtype)
    got = apart_twins(points, scores, pairs, 0.1)
    assert got.dtype == dtype and got.device == scores.device
    want = reference.apart_twins_loop(points.cpu().double(), scores.cpu().double(), pairs, 0.1)
    got = got.cpu()
    assert torch.equal(torch.isinf(got), torch.isinf(want)) and not got.isnan().any()
    assert not torch.equal(got, scores.cpu())  # something was re-scored
    assert_close(got[torch.isfinite(got)], want[torch.isfinite(want)].to(dtype),
                 atol=1e-12 if dtype == torch.float64 else 1e-4, rtol=0)
    scores, points = scores.cpu(), points.cpu()
    assert torch.equal(got[1, 1], scores[1, 1]) and torch.equal(got[1, 2], scores[1, 2])
    finite = torch.isfinite(scores)
    assert (got[finite] <= scores[finite]).all()  # never raised


def test_apart_twins_moves_the_weaker_twin_off_the_stronger_ones_place() -> None:
    # Both calves' best proposals on one leg (A): the left calf's at A or far off, the right calf's at A or on the
    # other leg (B). Each is re-scored by what its twin loses to make room; the best pair (left A, right B) comes
    # first; the head, not a twin, keeps its scores.
    points = torch.tensor([[[[0.0, 0.0, 0.3], [0.5, 0.0, 0.3]],  # head
                            [[0.0, 0.0, 0.3], [0.9, 0.0, 0.3]],  # left calf: A, far off
                            [[0.02, 0.0, 0.3], [0.25, 0.0, 0.3]]]], dtype=torch.float64)  # right calf: A, B
    scores = torch.tensor([[[5.0, 1.0], [10.0, -20.0], [9.0, 6.0]]], dtype=torch.float64)
    got = apart_twins(points, scores, [(1, 2)], 0.1)
    assert torch.equal(got[0, 0], scores[0, 0])
    assert got[0, 1].tolist() == [10.0 - (9.0 - 6.0), -20.0]  # left at A: the right calf goes to B (loses 3)
    assert got[0, 2].tolist() == [9.0 - (10.0 - -20.0), 6.0]  # right at A: the left one goes far off (loses 30)
    assert got[0, 1].argmax() == 0 and got[0, 2].argmax() == 1  # the best pair first


def test_apart_twins_cannot_part_twins_with_nowhere_else_to_go() -> None:
    # Every proposal of both calves in one place: the lowest-scoring fallback wins and both keep their places; a
    # twin with a single valid proposal (its lowest is its best) changes nothing.
    points = torch.zeros(1, 2, 2, 3, dtype=torch.float64)
    scores = torch.tensor([[[10.0, 0.0], [9.0, 0.0]]], dtype=torch.float64)
    got = apart_twins(points, scores, [(0, 1)], 0.1)
    assert got.tolist() == [[[10.0 - 9.0, 0.0 - 9.0], [9.0 - 10.0, 0.0 - 10.0]]] and (got.argmax(-1) == 0).all()
    single = scores.clone()
    single[0, 1, 1] = -math.inf
    assert torch.equal(apart_twins(points, single, [(0, 1)], 0.1)[0, 0], scores[0, 0])


def test_apart_twins_errors() -> None:
    points, scores = torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 3)
    with pytest.raises(ValueError, match="radius_m"):
        apart_twins(points, scores, [(0, 1)], 0.0)
    with pytest.raises(ValueError, match="points"):
        apart_twins(points[:, :, :2], scores, [(0, 1)], 0.1)
    for pairs in ([(0, 0)], [(0, 2)], [(0, 1), (1, 0)]):  # a limb in two pairs: all pairs are re-scored at once
        with pytest.raises(ValueError, match="pairs"):
            apart_twins(points, scores, pairs, 0.1)
    assert torch.equal(apart_twins(points, scores, [], 0.1), scores)
    assert apart_twins(points[:, :, :0], scores[:, :, :0], [(0, 1)], 0.1).shape == (1, 2, 0)  # no proposals


def test_support_first_matches_the_loop_reference(dtype: torch.dtype, device: torch.device) -> None:
    g = torch.Generator().manual_seed(1)
    points = torch.rand(3, 4, 12, 3, generator=g, dtype=torch.float64) * 0.3  # several within 0.1 m of each other
    scores = torch.randn(3, 4, 12, generator=g, dtype=torch.float64) * 15
    scores[0, 1, 8:] = -math.inf  # invalid proposals
    scores[1, 2] = -math.inf  # a limb with none valid stays as it is
    points, scores = points.to(device, dtype), scores.to(device, dtype)
    got = support_first(points, scores, 0.1, 20.0)
    assert got.dtype == dtype and got.device == scores.device
    want = reference.support_first_loop(points.cpu().double(), scores.cpu(), 0.1, 20.0)
    got, scores = got.cpu(), scores.cpu()
    assert torch.equal(got, want)  # every value is a score or the next one below a place's best, in its dtype
    assert not torch.equal(got, scores)  # some limbs' spikes are lowered
    finite = torch.isfinite(scores)
    assert torch.equal(torch.isinf(got), ~finite) and (got[finite] <= scores[finite]).all()  # never raised


def test_support_first_puts_the_peak_of_a_dense_place_before_a_lone_spike() -> None:
    # A lone spike (score 30) and a place of five proposals within 4 cm (best 25): at T = 20 the place's support
    # (20 log sum exp(s / 20) over its five) beats the spike's 30, so its best comes first and the spike drops just
    # below it; at T = 1 the spike's own score wins and nothing changes. One proposal alone is left as it is.
    place = torch.tensor([[0.0, 0.0, 1.0], [0.02, 0.0, 1.0], [0.0, 0.02, 1.0], [0.0, 0.0, 1.02], [0.02, 0.02, 1.0]])
    points = torch.cat([torch.tensor([[0.5, 0.0, 1.0]]), place])[None, None].double()  # (1, 1, 6, 3)
    scores = torch.tensor([[[30.0, 25.0, 24.0, 23.0, 22.0, 21.0]]], dtype=torch.float64)
    got = support_first(points, scores, 0.1, 20.0)
    assert got[0, 0, 1:].tolist() == scores[0, 0, 1:].tolist()  # the place keeps its scores
    assert got[0, 0, 0] == math.nextafter(25.0, -math.inf) and got[0, 0].argmax() == 1
    assert torch.equal(support_first(points, scores, 0.1, 1.0), scores)
    one = torch.tensor([[[7.0, -math.inf]]], dtype=torch.float64)
    assert torch.equal(support_first(points[:, :, :2], one, 0.1, 20.0), one)


def test_support_first_errors() -> None:
    points, scores = torch.zeros(1, 2, 3, 3), torch.zeros(1, 2, 3)
    for bad in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="radius_m"):
            support_first(points, scores, bad, 20.0)
        with pytest.raises(ValueError, match="temperature"):
            support_first(points, scores, 0.1, bad)
    for bad in (True, "0.1"):
        with pytest.raises(ValueError, match="radius_m"):
            support_first(points, scores, bad, 20.0)
    with pytest.raises(ValueError, match="points"):
        support_first(points[:, :, :2], scores, 0.1, 20.0)
    with pytest.raises(ValueError, match="scores"):
        support_first(points, scores[0], 0.1, 20.0)
    empty = torch.zeros(1, 2, 0)
    assert support_first(torch.zeros(1, 2, 0, 3), empty, 0.1, 20.0).shape == empty.shape


def test_clear_of_puts_the_best_proposal_clear_of_the_references_best_first() -> None:
    # Limb 0 (an upper arm) against limb 1 (its lower arm), whose best lies at the origin: limb 0's proposals within
    # 0.2 m of it that score at or above its best clear one (8) drop just below that one; the others keep theirs.
    points = torch.zeros(2, 2, 4, 3, dtype=torch.float64)
    points[:, 0, :, 0] = torch.tensor([0.05, 0.5, 0.1, 0.6], dtype=torch.float64)  # near, far, near, far
    points[:, 1, :, 0] = torch.tensor([0.0, 1.0, 2.0, 3.0], dtype=torch.float64)
    scores = torch.tensor([[[10.0, 8.0, 9.0, 3.0], [5.0, 1.0, -math.inf, 0.0]],
                           [[10.0, 8.0, 9.0, 3.0], [-math.inf, -math.inf, -math.inf, -math.inf]]], dtype=torch.float64)
    got = lt.scoring.clear_of(points, scores, [(0, 1, 0.2)])
    below = math.nextafter(8.0, -math.inf)
    assert got[0, 0].tolist() == [below, 8.0, below, 3.0] and got[0, 0].argmax() == 1
    assert torch.equal(got[0, 1], scores[0, 1]) and torch.equal(got[1], scores[1])  # the reference; none to clear
    near = points.clone()
    near[:, 0, :, 0] = 0.01  # every proposal near the reference's best: nothing to put first
    assert torch.equal(lt.scoring.clear_of(near, scores, [(0, 1, 0.2)]), scores)
    assert torch.equal(lt.scoring.clear_of(points, scores, []), scores)
    with pytest.raises(ValueError, match="pairs"):
        lt.scoring.clear_of(points, scores, [(0, 0, 0.2)])
    with pytest.raises(ValueError, match="pairs"):
        lt.scoring.clear_of(points, scores, [(0, 2, 0.2)])
    with pytest.raises(ValueError, match="pairs"):
        lt.scoring.clear_of(points, scores, [(0, 1, 0.0)])
    with pytest.raises(ValueError, match="points"):
        lt.scoring.clear_of(points[:, :, :2], scores, [(0, 1, 0.2)])
    for bad in ((0, 1), (0.0, 1, 0.2), (True, 1, 0.2)):
        with pytest.raises(ValueError, match="pairs"):
            lt.scoring.clear_of(points, scores, [bad])
    none = lt.scoring.clear_of(points[:, :, :0], scores[:, :, :0], [(0, 1, 0.2)])  # no proposals: nothing to rank
    assert none.shape == (2, 2, 0)
    tied = scores.clone()
    tied[0, 0] = torch.tensor([10.0, 8.0, 8.0, 3.0], dtype=torch.float64)  # a near proposal tied with the clear best
    got = lt.scoring.clear_of(points, tied, [(0, 1, 0.2)])
    assert got[0, 0].tolist() == [below, 8.0, below, 3.0]  # ties go below: the clear proposal ranks first


def test_off_silhouette_matches_a_per_point_opencv_loop(capture, detector):
    # Each view whose image holds the centre takes cost x the share of the segment's 8 points (centre -+ half
    # length along the axis) that land off its silhouette: cv2.projectPoints per view, the nearest pixel, points
    # behind a camera or outside its image off.
    import cv2

    index = [_TRAIN, _TRAIN + 3]
    masks = capture.true_masks(index)  # (2, V, H, W)
    rig = detector.rig
    g = torch.Generator().manual_seed(3)
    order = [capture.joint_names.index(n) for n in lt.body.JOINT_NAMES]
    centres = lt.body.limb_poses(capture.joints[index][:, order].double(), detector.limbs).centre  # (2, L, 3)
    points = centres[:, :, None] + 0.1 * torch.randn(2, len(detector.limbs), 3, 3, generator=g, dtype=torch.float64)
    axes = torch.nn.functional.normalize(torch.randn(points.shape, generator=g, dtype=torch.float64), dim=-1)
    scores = torch.randn(points.shape[:-1], generator=g)
    scores[1, 2, 1] = -math.inf
    half = detector.limb_lengths / 2
    got = lt.scoring.off_silhouette(points, axes, scores, masks, rig, half, 20.0)
    h, w = rig.max_image_size
    want = scores.clone()
    for b in range(2):
        for limb in range(len(detector.limbs)):
            t = torch.linspace(-1, 1, 8, dtype=torch.float64)[:, None]
            for k in range(3):
                segment = points[b, limb, k] + t * float(half[limb]) * axes[b, limb, k]  # (8, 3)
                for v in range(rig.num_views):
                    rvec = cv2.Rodrigues(rig.R[v].numpy())[0]
                    px = cv2.projectPoints(segment.numpy(), rvec, rig.t[v].numpy(), rig.K[v].numpy(),
                                           rig.dist[v].numpy())[0].reshape(-1, 2)
                    depth = segment @ rig.R[v, 2] + rig.t[v, 2]
                    z = float(points[b, limb, k] @ rig.R[v, 2] + rig.t[v, 2])  # the centre's depth
                    centre = cv2.projectPoints(points[b, limb, k][None].numpy(), rvec, rig.t[v].numpy(),
                                               rig.K[v].numpy(), rig.dist[v].numpy())[0].reshape(2).tolist()
                    if not (z > 0 and -0.5 <= centre[0] <= w - 0.5 and -0.5 <= centre[1] <= h - 0.5):
                        continue  # a view whose image does not hold the centre does not count
                    on = 0
                    for (u, row), z in zip(px.tolist(), depth.tolist(), strict=True):
                        col, line = math.floor(u + 0.5), math.floor(row + 0.5)
                        on += z > 0 and 0 <= col < w and 0 <= line < h and bool(masks[b, v, line, col])
                    want[b, limb, k] -= 20.0 * (1 - on / 8)
    assert_close(got, want.float(), atol=1e-4, rtol=0)
    assert torch.isinf(got[1, 2, 1]) and (got <= scores).all()  # never rises; -inf stays
    assert (got < scores).any() and (got > scores - 20.0 * rig.num_views).any()
    full = torch.ones_like(masks)
    assert torch.equal(lt.scoring.off_silhouette(points, axes, scores, full, rig, half, 20.0), scores)
    with pytest.raises(ValueError, match="cost_per_view"):
        lt.scoring.off_silhouette(points, axes, scores, masks, rig, half, 0.0)
    with pytest.raises(ValueError, match="half_lengths"):
        lt.scoring.off_silhouette(points, axes, scores, masks, rig, half[:2], 20.0)
    with pytest.raises(ValueError, match="samples"):
        lt.scoring.off_silhouette(points, axes, scores, masks, rig, half, 20.0, samples=1)
    with pytest.raises(ValueError, match="masks"):
        lt.scoring.off_silhouette(points, axes, scores, masks[:1], rig, half, 20.0)
    with pytest.raises(TypeError, match="half_lengths"):
        lt.scoring.off_silhouette(points, axes, scores, masks, rig, torch.ones(len(detector.limbs), dtype=torch.long),
                                  20.0)
    empty = lt.scoring.off_silhouette(points[:0], axes[:0], scores[:0], masks[:0], rig, half, 20.0)  # no frames
    assert empty.shape == (0, len(detector.limbs), 3)
    away = points.clone()
    away[0, 0, 0] += torch.tensor([0.0, 0.0, 100.0], dtype=torch.float64)  # high above, in no image: none counts
    assert lt.scoring.off_silhouette(away, axes, scores, masks, rig, half, 20.0)[0, 0, 0] == scores[0, 0, 0]


def test_joint_first_puts_the_pair_that_agrees_on_the_joint_first(dtype: torch.dtype, device: torch.device
                                                                   ) -> None:
    # Limb 0 (an upper arm, centre-to-elbow 0.15 m) and limb 1 (its lower arm, 0.1 m), axes along +z: limb 0's
    # proposals place the elbow at z = 0.15, 1.15, 2.15; limb 1's at z = -0.1, 0.9, 2.1. With sigma 0.1 m the two
    # third proposals, 0.05 m apart, give 9 + 4 - 0.125; the two bests, 0.25 m apart, 10 + 5 - 3.125; the rest less.
    points = torch.zeros(2, 3, 3, 3, dtype=torch.float64, device=device)
    points[:, 0, :, 2] = torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64)
    points[:, 1, :, 2] = torch.tensor([0.0, 1.0, 2.2], dtype=torch.float64)
    axes = torch.zeros_like(points)
    axes[..., 2] = 1.0
    scores = torch.tensor([[[10.0, 1.0, 9.0], [5.0, 2.0, 4.0], [7.0, 6.0, 5.0]],
                           [[10.0, 1.0, 9.0], [-math.inf, -math.inf, -math.inf], [7.0, 6.0, 5.0]]], dtype=dtype,
                          device=device)
    got = lt.scoring.joint_first(points, axes, scores, [(0, 1, 0.15, 0.1)], 0.1)
    assert got.dtype == dtype and got.device == points.device

    def below(x: float) -> float:  # the next value down in the scores' dtype
        return float(torch.nextafter(torch.tensor(x, dtype=dtype), torch.tensor(-math.inf, dtype=dtype)))

    assert got[0, 0].tolist() == [below(9.0), 1.0, 9.0]  # 0's third first, nothing rises
    assert got[0, 1].tolist() == [below(4.0), 2.0, 4.0]
    assert torch.equal(got[0, 2], scores[0, 2]) and torch.equal(got[1], scores[1])  # not paired; no lower arm
    wide = lt.scoring.joint_first(points, axes, scores, [(0, 1, 0.15, 0.1)], 10.0)  # the joint hardly counts
    assert torch.equal(wide, scores)  # the two bests stay first
    assert torch.equal(lt.scoring.joint_first(points, axes, scores, [], 0.1), scores)
    nan_points = points.clone()
    nan_points[0, 1, 0] = math.nan  # an invalid proposal's point counts as no pair
    assert torch.equal(lt.scoring.joint_first(nan_points, axes, scores, [(0, 1, 0.15, 0.1)], 0.1), got)
    none = lt.scoring.joint_first(points[:, :, :0], axes[:, :, :0], scores[:, :, :0], [(0, 1, 0.15, 0.1)], 0.1)
    assert none.shape == (2, 3, 0)
    for bad in ((0, 0, 0.1, 0.1), (0, 3, 0.1, 0.1), (0, 1, 0.0, 0.1), (0, 1, 0.1), (0.0, 1, 0.1, 0.1),
                (True, 1, 0.1, 0.1)):
        with pytest.raises(ValueError, match="pairs"):
            lt.scoring.joint_first(points, axes, scores, [bad], 0.1)
    with pytest.raises(ValueError, match="pairs"):  # a limb in two pairs
        lt.scoring.joint_first(points, axes, scores, [(0, 1, 0.1, 0.1), (1, 2, 0.1, 0.1)], 0.1)
    for bad in (0.0, -1.0, math.nan, True):
        with pytest.raises(ValueError, match="sigma_m"):
            lt.scoring.joint_first(points, axes, scores, [(0, 1, 0.15, 0.1)], bad)
    with pytest.raises(ValueError, match="axes"):
        lt.scoring.joint_first(points, axes[:, :, :2], scores, [(0, 1, 0.15, 0.1)], 0.1)


def test_sort_by_score_orders_by_a_key_and_keeps_the_scores() -> None:
    points = torch.arange(6.0).reshape(1, 1, 2, 3)
    scores, key = torch.tensor([[[1.0, 2.0]]]), torch.tensor([[[5.0, 3.0]]])
    views = torch.arange(4.0).reshape(2, 1, 1, 2, 1)  # (V, B, L, K, D / V)
    p, s, v = lt.scoring.sort_by_score(points, scores, views, key=key)
    assert torch.equal(p, points) and torch.equal(s, scores) and torch.equal(v, views)  # already in the key's order
    p, s, v = lt.scoring.sort_by_score(points, scores, views)
    assert torch.equal(p, points.flip(2)) and s.tolist() == [[[2.0, 1.0]]] and torch.equal(v, views.flip(3))
    with pytest.raises(ValueError, match="key"):
        lt.scoring.sort_by_score(points, scores, views, key=key[..., :1])


def test_keep_sides_drops_the_other_sides_candidates_where_the_agreement_is_enough():
    # limbs: a middle one, a left and a right arm (need 0.5), a left leg (need 0.9); the person's left is +y
    side = torch.tensor([0.0, 1.0, -1.0, 1.0])
    needed = torch.tensor([math.inf, 0.5, 0.5, 0.9])
    lateral = torch.tensor([0.3, -0.2, -0.04, 0.2])  # candidate 0 of each limb at +0.3 m; candidate 1 at these
    points = torch.zeros(2, 4, 2, 3)
    points[:, :, 0, 1] = 0.3
    points[:, :, 1, 1] = lateral
    points[:, :, :, 0] = torch.tensor([0.0, 0.4])  # 0.4 m ahead: the rule looks across only
    scores = torch.tensor([[1.0, 2.0]]).expand(2, 4, 2).clone()
    centre, left = torch.zeros(2, 3), torch.tensor([[0.0, 1.0, 0.0]]).expand(2, 3)
    kept = keep_sides(points, scores, centre=centre, left=left, agreement=torch.tensor([0.6, 0.95]), side=side,
                      needed=needed, margin_m=0.05)
    inf = -math.inf
    # frame 0 (agreement 0.6): the left arm's candidate at -0.2 m dropped, the right arm's at +0.3 m dropped (its
    # -0.04 m one stays: within the margin); the leg not placed; frame 1 (0.95): the leg's +0.2 m candidate kept too
    assert kept[0].tolist() == [[1.0, 2.0], [1.0, inf], [inf, 2.0], [1.0, 2.0]]
    assert kept[1].tolist() == [[1.0, 2.0], [1.0, inf], [inf, 2.0], [1.0, 2.0]]
    points[1, 3, :, 1] = -0.3  # the leg's candidates both on the right in frame 1: it keeps them all
    kept = keep_sides(points, scores, centre=centre, left=left, agreement=torch.tensor([0.6, 0.95]), side=side,
                      needed=needed, margin_m=0.05)
    assert kept[1, 3].tolist() == [1.0, 2.0]
    points[1, 3, 1, 1] = 0.1  # one of them back on the left: the other one is dropped
    kept = keep_sides(points, scores, centre=centre, left=left, agreement=torch.tensor([0.6, 0.95]), side=side,
                      needed=needed, margin_m=0.05)
    assert kept[1, 3].tolist() == [inf, 2.0]
    assert torch.equal(keep_sides(points, scores, centre=centre, left=left, agreement=torch.zeros(2), side=side,
                                  needed=needed, margin_m=0.05), scores)  # no agreement: nothing placed
    with pytest.raises(ValueError, match="needed"):
        keep_sides(points, scores, centre=centre, left=left, agreement=torch.zeros(2), side=side, needed=needed[:3],
                   margin_m=0.05)
