"""Detector: fit / propose / score / save / load on a tiny built-in capture, and every bad input."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

import limbtorch as lt
import limbtorch.carving
import limbtorch.crops
import limbtorch.pose
from limbtorch.carving import ray_table, sample_candidates
from limbtorch.pose import lookup_poses
from limbtorch.scoring import apart_twins, refine_points, score_points, select_top, support_first
from tests.conftest import SMALL_FRAMES as _FRAMES
from tests.conftest import SMALL_TRAIN as _TRAIN


def test_propose_shapes_order_and_determinism(capture, detector):
    frames = capture.frames([_TRAIN, _TRAIN + 3])
    props = detector.propose(frames)
    b, n_limbs, k = 2, len(detector.limbs), detector.config.top_k
    assert props.position.shape == (b, n_limbs, k, 3) and props.rotation.shape == (b, n_limbs, k, 3, 3)
    assert props.limbs == lt.body.PAPER_LIMB_NAMES
    assert props.valid.any(-1).all(), "every limb should have proposals on the person"
    r = props.log_ratio
    assert not torch.isnan(r).any() and (torch.isfinite(r) == props.valid).all()
    assert (r[..., :-1] >= r[..., 1:]).all(), "proposals are sorted by log ratio"
    assert torch.allclose(props.axis[props.valid].norm(dim=-1), torch.ones((), dtype=props.axis.dtype))
    assert ((props.train_index >= 0) == props.valid).all() and (props.train_index < _TRAIN).all()
    again = detector.propose(frames)
    assert torch.equal(again.position, props.position) and torch.equal(again.log_ratio, props.log_ratio)
    single = detector.propose(frames[0])  # (V, 3, H, W) is one frame
    assert single.num_frames == 1


def test_best_proposals_land_on_the_limbs(capture, detector):
    # Test frames inside the training walk: the best head and calf proposals lie near the true limbs.
    test = list(range(_TRAIN, _FRAMES))
    props = detector.propose(capture.frames(test))
    joints = capture.joints[test][:, [capture.joint_names.index(n) for n in lt.body.JOINT_NAMES]]
    truth = lt.body.limb_poses(joints, detector.limbs).centre
    err = (props.position[:, :, 0].double() - truth).norm(dim=-1)  # (B, L)
    head = detector.limbs.index("head")
    assert err[:, head].median() < 0.15, err[:, head]


def test_masks_argument_and_empty_frame(capture, detector):
    frames = capture.frames([_TRAIN])
    empty = torch.zeros(1, 4, 96, 128, dtype=torch.bool)
    props = detector.propose(frames, masks=empty)
    assert not props.valid.any() and (props.log_ratio == -math.inf).all() and not props.position.isnan().any()
    true = capture.true_masks([_TRAIN])
    assert detector.propose(frames, masks=true).valid.any()


def _truth(capture, detector, index):
    order = [capture.joint_names.index(n) for n in lt.body.JOINT_NAMES]
    return lt.body.limb_poses(capture.joints[index][:, order], detector.limbs).centre  # (B, L, 3)


def test_person_search_follows_the_person_and_keeps_one_of_two(capture, detector):
    # The search boxes sit on the located person: each frame's true limb centres lie in its own boxes.
    index = [0, 9, 18, 27]  # a quarter lap apart
    boxes, found = detector.search_boxes(capture.frames(index), capture.true_masks(index))
    truth = _truth(capture, detector, index).to(boxes)
    assert found.all() and ((truth >= boxes[:, :, 0]) & (truth <= boxes[:, :, 1])).all()
    world, everywhere = detector.with_config(search="world").search_boxes(capture.frames(index),
                                                                         capture.true_masks(index))
    assert everywhere.all() and torch.equal(world, detector.models.boxes.expand(4, -1, -1, -1))
    # Two people (the silhouettes of frames 0 and 35 together, 1.5 m apart): the search keeps to one of them,
    # the denser blob; its boxes hold that person's limbs and not the other's head.
    two = capture.true_masks([0]) | capture.true_masks([35])
    boxes, found = detector.search_boxes(capture.frames([0]), two)
    truth = _truth(capture, detector, [0, 35]).to(boxes)  # (2, L, 3)
    inside = ((truth >= boxes[:, :, 0]) & (truth <= boxes[:, :, 1])).all(-1)  # (2, L): person, limb
    head = detector.limbs.index("head")
    assert found.all() and inside.all(1).any() and not inside[:, head].all()
    assert detector.propose(capture.frames([0]), masks=two).valid.any()


def test_a_person_partly_outside_every_view_gives_what_is_seen(capture, detector):
    # The top third of every image cleared (the head and shoulders out of every view): no error, the person is
    # still found from what is left, the calves' best proposals still lie on the two calves, left/right tolerant
    # (the small test model, with its turned training calf crops, swaps the calves of frame 32 under the cut: each
    # best proposal 0.01-0.02 m from the other calf; without the turned crops 0.09 and 0.04 m from its own)
    index = [_TRAIN + 1, _TRAIN + 2]
    frames, masks = capture.frames(index), capture.true_masks(index)
    cut = masks.clone()
    cut[..., : masks.shape[-2] // 3, :] = False
    _, found = detector.search_boxes(frames, cut)
    props = detector.propose(frames, masks=cut)
    truth = _truth(capture, detector, index).to(props.position)
    calves = [detector.limbs.index("left_calf"), detector.limbs.index("right_calf")]
    best = props.position[:, calves, 0]  # (B, 2, 3)
    straight = (best - truth[:, calves]).norm(dim=-1).amax(-1)  # (B,) the worse calf
    swapped = (best - truth[:, calves].flip(1)).norm(dim=-1).amax(-1)
    assert found.all() and props.valid[:, calves].all() and (torch.minimum(straight, swapped) < 0.1).all()
    assert not props.position.isnan().any() and not props.log_ratio.isnan().any()


def test_occlusion_scores_hidden_views_as_missing(capture, detector):
    frames, masks = capture.frames([_TRAIN]), capture.true_masks([_TRAIN])
    plain = detector.propose(frames, masks=masks)
    hidden = detector.with_config(occlusion=True).propose(frames, masks=masks)
    assert hidden.valid.any() and not torch.equal(hidden.log_ratio, plain.log_ratio)


def test_score_matches_proposals(capture, detector):
    frames = capture.frames([_TRAIN])
    # Proposals carry the candidate point's score (less nothing: no segment cost here); score() at that point (no
    # pose offset in default fits).
    props = detector.with_config(silhouette_cost=None).propose(frames, masks=capture.true_masks([_TRAIN]))
    scores = detector.score(frames, "head", props.position[:, 0])
    assert scores.shape == (1, detector.config.top_k)
    valid = props.valid[0, 0]
    torch.testing.assert_close(scores[0, valid].double(), props.log_ratio[0, 0, valid].double(), rtol=1e-4,
                               atol=1e-2)
    with pytest.raises(ValueError, match="limb_name"):
        detector.score(frames, "tail", props.position[:, 0])


def test_without_background_needs_masks(capture, detector):
    bare = lt.Capture.from_tensors(capture.rig, capture.frames(list(range(12))),
                                   joints=capture.joints[:12], joint_names=capture.joint_names)
    with pytest.raises(ValueError, match="search='world'"):  # nothing to locate the person with in training
        lt.Detector.fit(bare, range(12), detector.config, progress=False)
    with pytest.raises(ValueError, match="silhouette_channel=False"):  # nor the crops' silhouette channel
        lt.Detector.fit(bare, range(12), replace(detector.config, search="world", silhouette_channel=True),
                        progress=False)
    det = lt.Detector.fit(bare, range(12), replace(detector.config, search="world"), progress=False)
    assert det.background is None and det.models.search is None
    with pytest.raises(ValueError, match="masks"):
        det.propose(capture.frames([3]))
    assert det.propose(capture.frames([3]), masks=capture.true_masks([3])).valid.any()
    with_bg = det.with_background(detector.background)
    assert with_bg.propose(capture.frames([3])).valid.any()
    with pytest.raises(ValueError, match="world boxes only"):
        det.with_config(search="person")
    # The training frames' silhouettes given, the person-relative search is fitted on them.
    det = lt.Detector.fit(bare, range(12), detector.config, progress=False, masks=capture.true_masks(list(range(12))))
    assert det.models.search is not None
    assert det.propose(capture.frames([3]), masks=capture.true_masks([3])).valid.any()


def test_bad_inputs(capture, detector):
    frames = capture.frames([_TRAIN])
    with pytest.raises(ValueError, match="frames"):
        detector.propose(frames[:, :3])
    with pytest.raises(ValueError, match="frames"):
        detector.propose(frames[..., :64])
    with pytest.raises(TypeError, match="frames"):
        detector.propose(frames.to(torch.int32))
    with pytest.raises(ValueError, match="masks"):
        detector.propose(frames, masks=torch.zeros(1, 4, 10, 10, dtype=torch.bool))
    with pytest.raises(TypeError, match="masks"):
        detector.propose(frames, masks=torch.zeros(1, 4, 96, 128))
    with pytest.raises(ValueError, match="limb"):
        lt.DetectorConfig(limbs=("head", "tail"))
    with pytest.raises(ValueError, match="top_k"):
        lt.DetectorConfig(top_k=0)
    no_joints = lt.Capture.from_tensors(capture.rig, frames)
    with pytest.raises(ValueError, match="joints"):
        lt.Detector.fit(no_joints, [0], progress=False)
    with pytest.raises(TypeError, match="background"):
        detector.with_background("not a model")


def _view_rotations(models, rig, points, views):
    """Each view's rotation estimate (V, B, L, K, 3, 3) and whether it had one, from public functions."""
    m = lookup_poses(models.view_bank.coefficients(views), models.view_pose_bank)  # (V, B, L, K)
    limb = torch.arange(views.shape[2])[:, None]
    sight = lt.pose.ray_frames(rig.centers, rig.R, points).movedim(-3, 0)  # (V, B, L, K, 3, 3)
    return sight @ models.view_pose_bank.rotation[limb, m.clamp(min=0)].to(sight), m >= 0


def test_propose_is_the_public_stages_composed(capture, detector):
    # Detector.propose is the pipeline of public stage functions: composed by hand they give the same proposals.
    frames = capture.frames([_TRAIN, _TRAIN + 3])
    masks = capture.true_masks([_TRAIN, _TRAIN + 3])
    cfg, models, rig = detector.config, detector.models, detector.rig
    k = cfg.views_needed(rig.num_views)
    assert k == 3  # "auto": 3 of the 4 views
    keys = limbtorch.carving.frame_keys(frames, cfg.seed)  # each frame's own stream of draws
    images = lt.crops.to_float_images(frames, grey=cfg.grey)
    where = models.search.locate(masks, rig, cfg.person_voxel_m, k)  # the person-relative search
    assert where.found.all()
    cand = sample_candidates(masks, rig, models.search.boxes(where), cfg.n_rays, cfg.step_m, keys,
                             rays=ray_table(rig), max_candidates=cfg.max_candidates, min_views=k)
    crops = dict(crop_size_px=cfg.crop_size_px, chunk_points=cfg.chunk_points, appearance=cfg.appearance,
                 in_image=True,  # scored on the views whose image a point falls in
                 silhouettes=masks if cfg.silhouette_channel else None)  # the crops' channel
    scores, views = score_points(images, rig, models, cand.points, cand.valid, return_views=True, **crops)
    # sides="facing": the person's left from the head's best candidate (each view that sees it: the mean left axis of
    # the 20 nearest training crops, turned along its line of sight; summed: lt.pose.person_left), and each left
    # (right) limb's candidates more than 5 cm on the right (left) dropped where the views agree well enough: 0.5 for
    # the arms, 0.9 for the calves (lt.scoring.keep_sides)
    head, b = detector.limbs.index("head"), torch.arange(2)
    best = scores[:, head].argmax(-1)
    centre = cand.points[b, head, best]  # (B, 3)
    seen = rig.project(centre[:, None])[2][..., 0]  # (B, V)
    left, agreement = lt.pose.person_left(models.view_appearance[head].coefficients(views[:, b, head, best]),
                                          models.view_poses[head], lt.pose.ray_frames(rig.centers, rig.R, centre),
                                          seen, 20)
    assert seen.all() and agreement[0] >= 0.5 and (agreement < 0.9).all()  # the arms placed in frame 0, no calf
    side = torch.tensor([0.0 if n == "head" else 1.0 if n.startswith("left_") else -1.0 for n in detector.limbs])
    needed = torch.tensor([0.5 if "arm" in n else 0.9 if "calf" in n else math.inf for n in detector.limbs])
    ruled = lt.scoring.keep_sides(cand.points, scores, centre=centre, left=left.to(cand.points),
                                  agreement=agreement, side=side.double(), needed=needed.double(), margin_m=0.05)
    assert not torch.equal(ruled, scores)  # the rule drops candidates on these frames
    # off_axis: a limb's candidates nearer the person's vertical axis than its centres came in training (less 2 cm)
    clear = models.search.off_axis(cand.points, where)  # (B, L, N)
    assert not clear[cand.valid].all() and models.search.inner[detector.limbs.index("head")] == 0
    kept = torch.where(clear, ruled, -torch.inf)
    ruled = torch.where(torch.isfinite(kept).any(-1, keepdim=True), kept, ruled)
    points, scores, views = select_top(cand.points, ruled, views, cfg.top_k)
    # each limb's best-supported place first (support_m); then the twins kept apart (apart_m): the calves, upper and
    # lower arms re-scored by their pair's joint model; the refinement takes the first in that order, the rules run
    # again on the refined log ratios
    twins = lt.body.twin_pairs(detector.limbs)
    assert len(twins) == 3
    # then each upper arm's best clear of its lower arm's best by the centres' distance at a 90-degree elbow
    elbows = lt.body.elbow_pairs(detector.limbs, detector.limb_lengths.tolist(), cfg.elbow_deg)

    def ranked(points, scores):
        apart = apart_twins(points, support_first(points, scores, cfg.support_m, cfg.support_temperature), twins,
                            cfg.apart_m)
        return lt.scoring.clear_of(points, apart, elbows)

    points, scores, views = lt.scoring.sort_by_score(points, scores, views, key=ranked(points, scores))
    points, scores, views = refine_points(images, rig, models, points, scores, views, step_m=cfg.step_m,
                                          count=cfg.refine_top, **crops)
    points, scores, views = lt.scoring.sort_by_score(points, ranked(points, scores), views)
    # the pose from any view: each view's nearest single-view training crop, turned along its line of sight
    world, found = _view_rotations(models, rig, points, views)
    rotation = lt.pose.fuse_rotations(world.movedim(0, -3), found.movedim(0, -1).to(world))
    posed = detector.with_config(silhouette_cost=None, joint_sigma_m=None).propose(frames, masks=masks)
    assert torch.equal(posed.position, points) and torch.equal(posed.log_ratio, scores) and posed.valid.any()
    torch.testing.assert_close(posed.rotation, rotation.to(points))
    torch.testing.assert_close(posed.axis, rotation[..., 2].to(points))
    # last, the rules on the poses: each view takes 20 x the share of a proposal's limb segment (its centre -+ half
    # its training length along its axis) off its silhouette (silhouette_cost); then each upper and lower arm ranked
    # together where their proposals place the elbow (joint_sigma_m, 3 cm); then the twins kept apart again
    covered = lt.scoring.off_silhouette(posed.position, posed.axis, posed.log_ratio, masks, rig,
                                        detector.limb_lengths / 2, cfg.silhouette_cost)
    assert (covered < posed.log_ratio).any()
    joints = lt.body.joint_pairs(detector.limbs, detector.limb_lengths.tolist())
    assert [(detector.limbs[a], detector.limbs[b]) for a, b, _, _ in joints] == [
        ("left_upper_arm", "left_lower_arm"), ("right_upper_arm", "right_lower_arm")]
    props = detector.propose(frames, masks=masks)
    joined = lt.scoring.joint_first(posed.position, posed.axis, covered, joints, cfg.joint_sigma_m)
    want = posed.ranked_by(apart_twins(posed.position, joined, twins, cfg.apart_m))
    for name in ("position", "axis", "rotation", "log_ratio", "train_index", "valid"):
        assert torch.equal(getattr(props, name), getattr(want, name)), name
    anywhere = detector.with_config(sides="any").propose(frames, masks=masks)
    assert torch.equal(anywhere.position[:, head], props.position[:, head])  # the head is not moved


def test_sides_rule_places_the_arms_at_half_agreement_and_the_legs_at_nine_tenths(detector):
    # the documented thresholds (DetectorConfig.sides): arms 0.5, legs 0.9, the head and the torso never
    side, needed = detector._side_rule()
    want = {"head": (0.0, math.inf), "left_upper_arm": (1.0, 0.5), "right_upper_arm": (-1.0, 0.5),
            "left_lower_arm": (1.0, 0.5), "right_lower_arm": (-1.0, 0.5), "left_calf": (1.0, 0.9),
            "right_calf": (-1.0, 0.9)}
    assert [(float(a), float(b)) for a, b in zip(side, needed, strict=True)] == [want[n] for n in detector.limbs]


def _rule_alone(detector: lt.Detector, rule: str) -> lt.Detector:
    """The detector with one ranking rule (a config field) and no other, nor the refinement: with the rule set to
    None it gives the same proposals, in their log ratios' order."""
    others = {"support_m", "apart_m", "elbow_deg", "silhouette_cost", "joint_sigma_m"} - {rule}
    return detector.with_config(refine_top=0, **dict.fromkeys(others))


def test_twins_apart_rescores_and_reorders_the_same_proposals(capture, detector):
    frames = capture.frames([_TRAIN, _TRAIN + 3])
    plain = _rule_alone(detector, "apart_m")
    together = plain.with_config(apart_m=None).propose(frames)
    apart = plain.propose(frames)
    head = detector.limbs.index("head")
    assert torch.equal(apart.position[:, head], together.position[:, head])  # not a twin
    assert torch.equal(apart.log_ratio[:, head], together.log_ratio[:, head])
    assert (apart.log_ratio != together.log_ratio).any()  # these frames' twins are re-scored
    cleared = 0
    for pair in lt.body.twin_pairs(detector.limbs):
        for limb, twin in (pair, pair[::-1]):
            for b in range(2):  # the same proposals, each no higher than its log ratio, sorted by the new score
                was = together.position[b, limb].tolist()
                assert sorted(apart.position[b, limb].tolist()) == sorted(was)
                raw_of = {tuple(p): s for p, s in zip(was, together.log_ratio[b, limb].tolist(), strict=True)}
                raw = torch.tensor([raw_of[tuple(p)] for p in apart.position[b, limb].tolist()]).to(apart.log_ratio)
                score = apart.log_ratio[b, limb]
                assert (score <= raw).all() and (score[:-1] >= score[1:]).all()
                # a proposal whose twin's best lies apart from it keeps its log ratio
                clear = (apart.position[b, limb] - together.position[b, twin, 0]).norm(dim=-1) >= 0.1
                assert torch.equal(apart.log_ratio[b, limb][clear], raw[clear])
                cleared += int(clear.sum())
    assert cleared > 0
    with pytest.raises(ValueError, match="apart_m"):
        lt.DetectorConfig(apart_m=0.0)
    with pytest.raises(ValueError, match="apart_m"):
        lt.DetectorConfig(apart_m=True)
    assert lt.DetectorConfig.from_json(lt.DetectorConfig(apart_m=None).to_json()).apart_m is None


def test_propose_finds_the_person_the_same_with_and_without_its_voxel_table(capture, detector, monkeypatch):
    # The person's hull is looked up in a voxel table up to _PERSON_TABLE_BYTES, carved coarse to fine beyond.
    frames = capture.frames([_TRAIN, _TRAIN + 5])
    fresh = detector.with_config()
    assert fresh._person_table is not None
    monkeypatch.setattr(lt.detector, "_PERSON_TABLE_BYTES", 1)
    carved = detector.with_config()
    assert carved._person_table is None
    a, b = fresh.propose(frames), carved.propose(frames)
    for name in ("position", "log_ratio", "valid", "train_index"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_elbow_rule_puts_each_upper_arms_best_clear_of_its_lower_arms(capture, detector):
    frames = capture.frames(list(range(_TRAIN, _TRAIN + 6)))
    plain = _rule_alone(detector, "elbow_deg")
    bent = plain.with_config(elbow_deg=None).propose(frames)
    ruled = plain.propose(frames)
    lengths = detector.limb_lengths
    for side in ("left_", "right_"):
        up, low = detector.limbs.index(side + "upper_arm"), detector.limbs.index(side + "lower_arm")
        reach = float(torch.hypot(lengths[up], lengths[low])) / 2  # the centres' distance at a right angle
        assert torch.equal(ruled.position[:, low], bent.position[:, low])  # the lower arm is the reference
        for b in range(len(frames)):
            assert sorted(ruled.position[b, up].tolist()) == sorted(bent.position[b, up].tolist())
            away = (ruled.position[b, up] - ruled.position[b, low, 0]).norm(dim=-1) >= reach - 1e-6
            finite = torch.isfinite(ruled.log_ratio[b, up])
            if (away & finite).any():  # its best is clear of the lower arm's best wherever one can be
                assert away[0]
            score = ruled.log_ratio[b, up]
            assert (score[:-1] >= score[1:]).all() and score.max() <= bent.log_ratio[b, up].max()
    head = detector.limbs.index("head")
    assert torch.equal(ruled.position[:, head], bent.position[:, head])
    assert (ruled.log_ratio != bent.log_ratio).any()  # some upper arm's proposals sat on its elbow on these frames
    for bad in (0.0, 180.0, -10.0, True, "90", math.nan):
        with pytest.raises(ValueError, match="elbow_deg"):
            lt.DetectorConfig(elbow_deg=bad)
    assert lt.DetectorConfig.from_json(lt.DetectorConfig(elbow_deg=None).to_json()).elbow_deg is None


def test_joint_rule_ranks_each_arms_upper_and_lower_proposals_together(capture, detector):
    frames = capture.frames(list(range(_TRAIN, _TRAIN + 6)))
    plain = detector.with_config(apart_m=None)  # the rule alone (its twins are not kept apart after it)
    alone = plain.with_config(joint_sigma_m=None).propose(frames)
    sigma = detector.config.joint_sigma_m
    joined = plain.propose(frames)
    lengths = detector.limb_lengths.double()
    moved = 0
    for side in ("left_", "right_"):
        up, low = detector.limbs.index(side + "upper_arm"), detector.limbs.index(side + "lower_arm")
        for b in range(len(frames)):
            for limb in (up, low):  # the same proposals, never raised, sorted
                assert sorted(joined.position[b, limb].tolist()) == sorted(alone.position[b, limb].tolist())
                score = joined.log_ratio[b, limb]
                assert (score[:-1] >= score[1:]).all() and score.max() <= alone.log_ratio[b, limb].max()
            # the first two maximise the log ratios less the elbow's squared mismatch over every pair of proposals
            elbow_up = alone.position[b, up] + alone.axis[b, up] * lengths[up] / 2  # (K, 3)
            elbow_low = alone.position[b, low] - alone.axis[b, low] * lengths[low] / 2
            total = (alone.log_ratio[b, up, :, None].double() + alone.log_ratio[b, low, None].double()
                     - torch.cdist(elbow_up, elbow_low).square() / (2 * sigma ** 2))
            i, j = divmod(int(total.argmax()), total.shape[1])
            assert torch.equal(joined.position[b, up, 0], alone.position[b, up, i])
            assert torch.equal(joined.position[b, low, 0], alone.position[b, low, j])
            assert joined.log_ratio[b, up, 0] == alone.log_ratio[b, up, i]  # the chosen keep their log ratios
            moved += (i, j) != (0, 0)
    assert moved > 0  # some arm's pair is not its two bests on these frames
    for name in ("head", "left_calf", "right_calf"):  # at no joint with another limb
        limb = detector.limbs.index(name)
        assert torch.equal(joined.position[:, limb], alone.position[:, limb])
        assert torch.equal(joined.log_ratio[:, limb], alone.log_ratio[:, limb])
    for bad in (0.0, -0.03, math.inf, True, "0.03"):
        with pytest.raises(ValueError, match="joint_sigma_m"):
            lt.DetectorConfig(joint_sigma_m=bad)
        with pytest.raises(ValueError, match="silhouette_cost"):
            lt.DetectorConfig(silhouette_cost=bad)
    assert lt.DetectorConfig.from_json(lt.DetectorConfig(joint_sigma_m=None).to_json()).joint_sigma_m is None


def test_support_first_reorders_the_same_proposals_its_best_place_first(capture, detector):
    frames = capture.frames(list(range(_TRAIN, _TRAIN + 6)))
    plain = _rule_alone(detector, "support_m")  # the same proposals, with and without it
    spikes = plain.with_config(support_m=None).propose(frames)
    placed = plain.propose(frames)
    assert (placed.position[:, :, 0] != spikes.position[:, :, 0]).any()  # some limb's best moves on these frames
    for b in range(len(frames)):
        for limb in range(len(detector.limbs)):
            was, now = spikes.position[b, limb], placed.position[b, limb]
            assert sorted(now.tolist()) == sorted(was.tolist())
            raw_of = {tuple(p): s for p, s in zip(was.tolist(), spikes.log_ratio[b, limb].tolist(), strict=True)}
            raw = torch.tensor([raw_of[tuple(p)] for p in now.tolist()]).to(placed.log_ratio)
            score = placed.log_ratio[b, limb]
            assert (score <= raw).all() and (score[:-1] >= score[1:]).all()  # never raised, sorted
            assert score[0] == raw[0] or not torch.isfinite(raw[0])  # the best place's best keeps its log ratio
    both = detector.propose(frames)  # with refinement, both rules: the twins' best proposals still lie apart
    for a, b in lt.body.twin_pairs(detector.limbs):
        assert ((both.position[:, a, 0] - both.position[:, b, 0]).norm(dim=-1) >= detector.config.apart_m).all()
    for bad in (0.0, -0.1, True, math.inf, math.nan):
        with pytest.raises(ValueError, match="support_m"):
            lt.DetectorConfig(support_m=bad)
        with pytest.raises(ValueError, match="support_temperature"):
            lt.DetectorConfig(support_temperature=bad)
    assert lt.DetectorConfig.from_json(lt.DetectorConfig(support_m=None).to_json()).support_m is None


def test_review_findings_config_and_run_time_changes(capture, detector):
    frames = capture.frames([_TRAIN])
    for field in ({"limbs": tuple(reversed(detector.limbs))}, {"crop_size_px": (6, 6)}, {"grey": False},
                  {"crop_scale": 2.0}):
        with pytest.raises(ValueError, match=next(iter(field))):  # had relabelled limbs or failed deep inside
            detector.with_config(**field)
    assert detector.with_config(top_k=3).propose(frames).top_k == 3
    for bad in ({"top_k": 2.5}, {"n_rays": 100.5}, {"seed": "x"}, {"frames_per_batch": True}):
        with pytest.raises(TypeError, match=next(iter(bad))):
            lt.DetectorConfig(**bad)
    for bad in ({"fg_prior": 1.5}, {"fg_prior": math.nan}, {"background_components": 0}, {"box_margin_m": math.nan},
                {"step_m": math.inf}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            lt.DetectorConfig(**bad)
    with pytest.raises(TypeError, match="config"):
        lt.Detector.fit(capture, range(4), {"n_rays": 10}, progress=False)
    with pytest.raises(TypeError, match="capture"):
        lt.Detector.fit("a/folder", range(4), progress=False)
    with pytest.raises(IndexError, match="frames"):
        lt.Detector.fit(capture, range(_FRAMES, _FRAMES + 3), progress=False)
    with pytest.raises(TypeError, match="frames"):
        lt.Detector.fit(capture, [0.5, 1.5], progress=False)


def test_review_findings_empty_batches_float_frames_and_seeds(capture, detector):
    frames = capture.frames([_TRAIN])
    empty, real = detector.propose(frames[:0]), detector.propose(frames)
    assert empty.num_frames == 0 and empty.position.shape == (0, len(detector.limbs), 8, 3)
    assert all(getattr(empty, f).dtype == getattr(real, f).dtype
               for f in ("position", "axis", "rotation", "log_ratio", "train_index", "valid"))
    assert detector.score(frames, "head", torch.zeros(1, 0, 3)).shape == (1, 0)
    floats = detector.propose(frames.double() / 255)  # had failed with "Bad in-place call"
    assert floats.valid.any()
    a, b = detector.propose(frames, generator=7), detector.propose(frames, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a.position, b.position)
    with pytest.raises(TypeError, match="generator"):
        detector.propose(frames, generator="7")


def test_nan_and_0_255_float_frames_are_refused(capture, detector):
    frames = capture.frames([_TRAIN]).float() / 255
    frames[0, 0, 0, 0, 0] = math.nan
    with pytest.raises(ValueError, match="frames"):
        detector.propose(frames, masks=torch.ones(1, 4, 96, 128, dtype=torch.bool))
    with pytest.raises(ValueError, match="frames"):
        detector.propose(capture.frames([_TRAIN]).float())  # 0-255 floats
    # score_limbs too: both check the frames once, then score their float images unchecked
    centres = torch.zeros(1, len(detector.limbs), 2, 3)
    for bad in (frames, capture.frames([_TRAIN]).float()):
        with pytest.raises(ValueError, match="frames"):
            detector.score_limbs(bad, centres)


def test_score_limbs_scores_every_limb_at_once(capture, detector):
    frames = capture.frames([_TRAIN, _TRAIN + 1])
    centre = lt.body.limb_poses(capture.joints[[_TRAIN, _TRAIN + 1]].double(), detector.limbs).centre  # (B, L, 3)
    pos = centre[:, :, None] + torch.linspace(-0.05, 0.05, 5, dtype=torch.float64)[:, None]  # (B, L, 5, 3)
    pos[1, 2, 4] = torch.tensor([40.0, 0.0, 1.0], dtype=torch.float64)  # outside every view
    got = detector.score_limbs(frames, pos)  # (B, L, 5)
    assert got.shape == (2, len(detector.limbs), 5) and got.dtype == torch.float32
    assert got[1, 2, 4] == -math.inf and torch.isfinite(got).sum() == got.numel() - 1
    for i, name in enumerate(detector.limbs):  # the one-limb form (per-model log likelihoods) agrees
        torch.testing.assert_close(got[:, i], detector.score(frames, name, pos[:, i]), rtol=1e-4, atol=1e-2)
    assert detector.score_limbs(frames, pos[:, :, :0]).shape == (2, len(detector.limbs), 0)
    with pytest.raises(ValueError, match="positions"):
        detector.score_limbs(frames, pos[:, :3])
    with pytest.raises(TypeError, match="positions"):
        detector.score_limbs(frames, pos.numpy())



def test_score_limbs_with_the_silhouette_channel_takes_the_frames_silhouettes(capture, silhouette_detector):
    # the crops' silhouette channel: by default the background model's silhouettes, as propose makes them
    detector = silhouette_detector
    frames = capture.frames([_TRAIN, _TRAIN + 1])
    centre = lt.body.limb_poses(capture.joints[[_TRAIN, _TRAIN + 1]].double(), detector.limbs).centre  # (B, L, 3)
    pos = centre[:, :, None] + torch.linspace(-0.05, 0.05, 5, dtype=torch.float64)[:, None]  # (B, L, 5, 3)
    got = detector.score_limbs(frames, pos)
    masks = detector.background.foreground(frames, prior_fg=detector.config.fg_prior)
    assert torch.equal(detector.score_limbs(frames, pos, masks), got) and torch.isfinite(got).all()
    assert not torch.equal(detector.score_limbs(frames, pos, torch.zeros_like(masks)), got)  # the channel is read
    for i, name in enumerate(detector.limbs):  # the one-limb form agrees
        torch.testing.assert_close(got[:, i], detector.score(frames, name, pos[:, i]), rtol=1e-4, atol=1e-2)
    bare = lt.Detector(detector.config, detector.rig, None, detector.models)  # no background model
    assert torch.equal(bare.score_limbs(frames, pos, masks), got)
    with pytest.raises(ValueError, match="masks"):
        bare.score_limbs(frames, pos)
    with pytest.raises(ValueError, match="masks"):
        bare.score(frames, "head", pos[:, 0])
    # propose crops the silhouettes it carves with: given masks, the channel holds them
    props = detector.propose(frames, masks=capture.true_masks([_TRAIN, _TRAIN + 1]))
    assert props.valid[:, :, 0].all()



def test_min_views_lets_a_ragged_view_miss_a_limb(capture, detector):
    # k of V: with view 0's silhouette losing its top half, the paper's rule (every view) finds no head or arm
    # candidates there; min_views = 3 keeps them, scored on the views that see them. min_views = V is the paper.
    frames = capture.frames([_TRAIN, _TRAIN + 2])
    masks = capture.true_masks([_TRAIN, _TRAIN + 2])
    masks[:, 0, : masks.shape[-2] // 2] = False
    every = detector.with_config(min_views=None).propose(frames, masks=masks)
    assert torch.equal(detector.with_config(min_views=4).propose(frames, masks=masks).log_ratio, every.log_ratio)
    three = detector.propose(frames, masks=masks)  # the default, "auto": 3 of the 4
    assert torch.equal(detector.with_config(min_views=3).propose(frames, masks=masks).log_ratio, three.log_ratio)
    head = detector.limbs.index("head")
    assert three.valid[:, head].sum() > every.valid[:, head].sum()
    assert not torch.isnan(three.log_ratio).any() and (torch.isfinite(three.log_ratio) == three.valid).all()
    with pytest.raises(ValueError, match="min_views"):
        lt.DetectorConfig(min_views=0)
    with pytest.raises(TypeError, match="min_views"):
        lt.DetectorConfig(min_views=2.5)
    with pytest.raises(ValueError, match="min_views"):
        detector.with_config(min_views=5).propose(frames, masks=masks)
    assert lt.DetectorConfig.from_json(lt.DetectorConfig(min_views=3).to_json()).min_views == 3
    assert lt.DetectorConfig().views_needed(4) == 3 and lt.DetectorConfig().views_needed(3) is None
    with pytest.raises(ValueError, match="min_views: expected an int, 'auto' or None"):
        lt.DetectorConfig(min_views="most")


def test_an_all_black_frame_gives_no_valid_proposals(capture, detector):
    # Issue 18 item 7: all-black frames read as foreground everywhere and gave 175 "valid" proposals (log ratios
    # -1,700 to -11,000). The person search finds no person-sized blob there: nothing valid.
    black = torch.zeros_like(capture.frames([_TRAIN]))
    masks = detector.background.foreground(black)
    assert masks.all()
    _, found = detector.search_boxes(black)
    props = detector.propose(black)
    assert not found.any() and not props.valid.any() and not props.position.isnan().any()
    assert detector.propose(capture.frames([_TRAIN])).valid.any()


def test_a_frames_proposals_do_not_depend_on_its_batch(capture, detector):
    # Issue 18 item 6: `--frames 5:15` gave rows 7-19 mm away from the same frames in a full run (one stream of
    # draws per call). Each frame now draws from its own stream: alone, in a batch, in another order or with
    # another frames_per_batch, it gets the same proposals.
    index = [_TRAIN, _TRAIN + 1, _TRAIN + 2, _TRAIN + 5]
    frames = capture.frames(index)
    whole = detector.propose(frames)
    for order in ([2], [3, 0], [1, 2, 3]):
        part = detector.propose(frames[order])
        assert torch.equal(part.position, whole.position[order]) and torch.equal(part.log_ratio,
                                                                                 whole.log_ratio[order])
    other = detector.with_config(frames_per_batch=3).propose(frames)
    assert torch.equal(other.position, whole.position)
    assert not torch.equal(detector.with_config(seed=1).propose(frames).position, whole.position)


def test_view_relative_scores_do_not_depend_on_camera_order_and_the_composites_do(capture, detector):
    # Issue 15: the rig's cameras permuted (frames, silhouettes and calibration alike): the view-relative model
    # scores every candidate as before (its log ratios are sums over the views), the composite's change.
    order = [2, 0, 3, 1]
    frames, masks = capture.frames([_TRAIN]), capture.true_masks([_TRAIN])
    boxes, _ = detector.search_boxes(frames, masks)
    cand = sample_candidates(masks, detector.rig, boxes, 600, 0.05, 0, rays=detector.ray_table(), max_candidates=256)
    images = lt.crops.to_float_images(frames)
    permuted_rig = detector.rig.select(order)
    channel = detector.config.silhouette_channel
    size = dict(crop_size_px=detector.config.crop_size_px, silhouettes=masks if channel else None)
    views = score_points(images, detector.rig, detector.models, cand.points, cand.valid, appearance="views", **size)
    permuted = dict(size, silhouettes=masks[:, order] if channel else None)
    again = score_points(images[:, order], permuted_rig, detector.models, cand.points, cand.valid, appearance="views",
                         **permuted)
    assert torch.isfinite(views).any()
    torch.testing.assert_close(again, views, rtol=1e-5, atol=1e-3)  # sums in another order: rounding only
    composite = score_points(images, detector.rig, detector.models, cand.points, cand.valid, **size)
    shuffled = score_points(images[:, order], permuted_rig, detector.models, cand.points, cand.valid, **permuted)
    ok = torch.isfinite(composite)
    assert (shuffled[ok] - composite[ok]).abs().median() > 10  # the composite's camera order is part of its model
    # the whole detector moved to the permuted rig proposes there (its random draws follow the views' order, so
    # its candidates are others): the head within 5 cm
    moved = detector.with_rig(permuted_rig, detector.background.select(order))
    a, b = detector.propose(frames, masks=masks), moved.propose(frames[:, order], masks=masks[:, order])
    assert b.valid[:, 0, 0].all() and float((b.position[:, 0, 0] - a.position[:, 0, 0]).norm()) < 0.05
    with pytest.raises(ValueError, match="appearance='composite' is tied to the training cameras"):
        detector.with_config(appearance="composite").with_rig(permuted_rig)


def test_propose_and_score_limbs_run_on_every_device(capture, detector, device):
    # The detector moved to each available device (cuda too, where torch sees one) proposes there and scores the
    # same positions as on the CPU (candidates may differ: the draws come from the device's generator).
    frames = capture.frames([_TRAIN, _TRAIN + 1])
    moved = detector.to(device)
    props = moved.propose(frames.to(device))
    assert props.position.device.type == device.type and props.log_ratio.device.type == device.type
    assert props.valid[:, :, 0].all() and torch.isfinite(props.log_ratio[:, :, 0]).all()
    at = detector.propose(frames).position[:, :, :3]  # (B, L, 3, 3) the CPU's top proposals
    here = moved.score_limbs(frames.to(device), at.to(device))
    assert here.device.type == device.type
    torch.testing.assert_close(here.cpu(), detector.score_limbs(frames, at), rtol=1e-4, atol=1e-2)
