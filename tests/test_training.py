"""Tests for limbtorch.training: limb boxes, segment distances and fitting the limb models from a capture."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

import limbtorch as lt
from limbtorch.body import JOINT_NAMES, limb_poses
from limbtorch.models import LimbModels
from limbtorch.silhouette import BackgroundModel
from limbtorch.training import fit_limb_boxes, fit_limb_models, segment_distance
from tests import reference
from tests.conftest import SMALL_TRAIN


def test_fit_limb_models_returns_the_parts_a_detector_runs(capture, detector):
    config = detector.config.__class__(**{**detector.config.__dict__, "limbs": ("head", "left_calf")})
    background, models = fit_limb_models(capture, range(12), config, progress=False)
    assert isinstance(background, BackgroundModel) and isinstance(models, LimbModels)
    assert len(models.appearance) == len(models.background) == len(models.poses) == 2
    order = [capture.joint_names.index(n) for n in JOINT_NAMES]
    centre = limb_poses(capture.joints[:12][:, order].double(), config.limbs).centre  # (T, L, 3)
    boxes = models.boxes.double()
    inside = (centre >= boxes[:, 0] + config.box_margin_m - 1e-6) & (centre <= boxes[:, 1] - config.box_margin_m + 1e-6)
    assert inside.all()  # the box spans the training centres, grown by the margin
    for table in models.poses:  # one pose per training frame with the limb in view, from those frames
        assert ((table.frame >= 0) & (table.frame < 12)).all() and table.frame.unique().numel() == table.frame.numel()
    # The same fit twice (same seed) gives the same models.
    again = fit_limb_models(capture, range(12), config, progress=False)[1]
    assert all(torch.equal(a.basis, b.basis) for a, b in zip(models.appearance, again.appearance, strict=True))


def test_turned_training_crops_join_only_the_turned_parts_single_view_models(capture, detector):
    limbs = ("head", "left_lower_arm", "left_calf")
    config = replace(detector.config, limbs=limbs, train_turns_deg=(-10.0, 10.0), turned_parts=("lower_arm",))
    _, turned = fit_limb_models(capture, range(12), config, progress=False)
    _, plain = fit_limb_models(capture, range(12), replace(config, train_turns_deg=()), progress=False)
    # the lower arm's single-view model: the mean of every view's crop of its training centres, unturned and turned
    images = lt.crops.to_float_images(capture.frames(list(range(12))))
    order = [capture.joint_names.index(n) for n in JOINT_NAMES]
    centre = limb_poses(capture.joints[:12][:, order].double(), limbs).centre[:, 1:2]  # (T, 1, 3)
    ok = centre.isfinite().all(-1)[:, 0]
    crops = [lt.crops.crop_views(images, capture.rig, centre.nan_to_num(), turned.extents[1:2], config.crop_size_px,
                                 angle_deg=a) for a in (0.0, -10.0, 10.0)]
    rows = torch.cat([views[:, ok & valid[:, 0], 0].reshape(-1, views.shape[-1]) for views, valid in crops])
    torch.testing.assert_close(turned.view_appearance[1].mean, rows.mean(0).to(turned.view_appearance[1].mean))
    assert not torch.equal(turned.view_appearance[1].mean, plain.view_appearance[1].mean)
    for i in (0, 2):  # not a turned part: the same single-view models
        assert torch.equal(turned.view_appearance[i].basis, plain.view_appearance[i].basis)
    for a, b in zip(turned.appearance, plain.appearance, strict=True):  # the composites learn the unturned crops
        assert torch.equal(a.basis, b.basis)
    assert torch.equal(turned.view_poses[1].rotation, plain.view_poses[1].rotation)  # the same examples' poses
    with pytest.raises(ValueError, match="turned_parts"):
        replace(config, turned_parts=("elbow",))
    for bad in ((float("inf"),), (0.0,), (10.0, 10), (360,), ("ten",)):
        with pytest.raises(ValueError, match="train_turns_deg"):
            replace(config, train_turns_deg=bad)
    for bad in (None, 10.0, "10"):
        with pytest.raises(TypeError, match="train_turns_deg"):
            replace(config, train_turns_deg=bad)
    with pytest.raises(TypeError, match="turned_parts"):
        replace(config, turned_parts=None)
    assert replace(config, train_turns_deg=[5, -7.5]).train_turns_deg == (5.0, -7.5)


def test_fit_limb_models_refuses_what_it_cannot_fit(capture, detector):
    no_joints = lt.Capture.from_tensors(capture.rig, capture.frames([0, 1]))
    with pytest.raises(ValueError, match="joints"):
        fit_limb_models(no_joints, None, detector.config, progress=False)
    with pytest.raises(ValueError, match="at least 2 training frames"):
        fit_limb_models(capture, [3], detector.config, progress=False)
    with pytest.raises(IndexError, match="frames"):  # as the capture's own indexing
        fit_limb_models(capture, [0, SMALL_TRAIN + 100], detector.config, progress=False)


def test_segment_distance_matches_a_loop():
    g = torch.Generator().manual_seed(2)
    points = torch.randn(3, 7, 3, generator=g, dtype=torch.float64)
    ends = torch.randn(3, 2, 3, generator=g, dtype=torch.float64)
    ends[1, 1] = ends[1, 0]  # a zero-length segment: the distance to its point
    got = segment_distance(points, ends)  # (3, 7)
    want = torch.tensor([[reference.segment_distance_one(points[i, n], ends[i]) for n in range(7)] for i in range(3)],
                        dtype=torch.float64)
    torch.testing.assert_close(got, want, rtol=0, atol=2e-4)  # the loop's spacing: |segment| / 40,000 < 2e-4


def test_fit_limb_boxes_refuses_unseen_limbs_and_bad_margins():
    centres = torch.zeros(4, 2, 3)
    centres[:, 1] = math.nan
    with pytest.raises(ValueError, match=r"limbs \[1\]"):  # had given an inf box
        fit_limb_boxes(centres, 0.1)
    with pytest.raises(ValueError, match="margin_m"):
        fit_limb_boxes(torch.zeros(2, 2, 3), math.nan)
    with pytest.raises(ValueError, match="centres"):
        fit_limb_boxes(torch.zeros(3, 2), 0.1)


def test_fit_limb_boxes_spans_the_finite_centres():
    centres = torch.tensor([[[0.0, 1.0, 2.0]], [[1.0, -1.0, math.nan]], [[0.5, 0.0, 3.0]]])
    boxes = fit_limb_boxes(centres, 0.1)  # (1, 2, 3); a row with a NaN is skipped
    torch.testing.assert_close(boxes, torch.tensor([[[-0.1, -0.1, 1.9], [0.6, 1.1, 3.1]]]))


def test_fit_takes_silhouettes_from_elsewhere(capture, detector):
    # A capture without empty-scene frames: given masks (a tensor or a callable) train the background models on
    # the carving search's candidates, as detection will see them; without them, on random box points.
    bare = lt.Capture.from_tensors(capture.rig, capture.frames(list(range(12))), joints=capture.joints[:12],
                                   joint_names=capture.joint_names)
    config = detector.config
    tensor_fit = fit_limb_models(bare, range(12), config, progress=False, masks=capture.true_masks(list(range(12))))
    calls = []

    def segmenter(index, frames):
        calls.append(list(index))
        return capture.true_masks(index)

    callable_fit = fit_limb_models(bare, range(12), config, progress=False, masks=segmenter)
    world = replace(config, search="world")  # without silhouettes: random box points
    random_fit = fit_limb_models(bare, range(12), world, progress=False)
    carved_fit = fit_limb_models(bare, range(12), world, progress=False, masks=capture.true_masks(list(range(12))))
    batches = [list(range(i, min(i + config.frames_per_batch, 12))) for i in range(0, 12, config.frames_per_batch)]
    assert tensor_fit[0] is None and calls == batches + batches  # locating the person, then the crops
    for a, b in zip(tensor_fit[1].background, callable_fit[1].background, strict=True):
        assert torch.equal(a.mean, b.mean)
    for a, c in zip(carved_fit[1].background, random_fit[1].background, strict=True):
        assert a.mean.shape == c.mean.shape and not torch.equal(a.mean, c.mean)
    det = lt.Detector.fit(bare, range(12), config, progress=False, masks=capture.true_masks(list(range(12))))
    assert det.propose(capture.frames([3]), masks=capture.true_masks([3])).valid.any()
    with pytest.raises(ValueError, match="masks"):
        fit_limb_models(bare, range(12), config, progress=False, masks=capture.true_masks(list(range(11))))
    with pytest.raises(TypeError, match="masks"):
        fit_limb_models(bare, range(12), config, progress=False, masks=capture.true_masks(list(range(12))).float())
    with pytest.raises(ValueError, match="masks"):  # the callable's output is checked too
        fit_limb_models(bare, range(12), config, progress=False, masks=lambda index, frames: frames)
    with pytest.raises(TypeError, match="masks"):
        fit_limb_models(bare, range(12), config, progress=False,
                        masks=lambda index, frames: capture.true_masks(index).float())
    with pytest.raises(TypeError, match="masks"):
        fit_limb_models(bare, range(12), config, progress=False, masks="segmenter")


def test_several_training_captures_pool_their_examples():
    # Issue 15 item 4: Detector.fit([capture_a, capture_b]) pools the subjects' examples into one model per limb;
    # a list of one capture is that capture's detector.
    config = lt.DetectorConfig(n_rays=300, max_candidates=64, top_k=4, crop_size_px=(6, 6), background_per_frame=4,
                               background_fit_frames=6)
    a = lt.synthetic.make_capture(frames=12, views=4, size=(72, 96), seed=0, background_frames=6)
    b = lt.synthetic.make_capture(frames=12, views=4, size=(72, 96), seed=1, background_frames=6)
    one = lt.Detector.fit(a, range(8), config, progress=False)
    listed = lt.Detector.fit([a], [range(8)], config, progress=False)
    assert torch.equal(one.models.poses[0].coefficients, listed.models.poses[0].coefficients)
    both = lt.Detector.fit([a, b], [range(8), [0, 2, 4, 6]], config, progress=False)
    frames = both.models.poses[0].frame.tolist()  # capture b's frames after capture a's 12
    assert sorted(frames) == list(range(8)) + [12, 14, 16, 18]
    assert both.models.view_poses[0].coefficients.shape[0] == 4 * 12  # every view of every example
    assert both.rig.names == a.rig.names and both.propose(b.frames([9])).valid.any()
    with pytest.raises(ValueError, match="one entry per capture"):
        lt.Detector.fit([a, b], range(8), config, progress=False)
    three = lt.synthetic.make_capture(frames=12, views=3, size=(72, 96), seed=1, background_frames=6)
    with pytest.raises(ValueError, match=r"\[3, 4\] cameras"):
        lt.Detector.fit([a, three], None, config, progress=False)
