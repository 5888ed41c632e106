"""Detector: fit / propose / score / save / load on a tiny built-in capture, and every bad input."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import load_file, save_file

import limbtorch as lt
import limbtorch.carving
import limbtorch.crops
from limbtorch.detector import pick_compact, pick_valid

_FRAMES, _TRAIN = 36, 30


@pytest.fixture(scope="module")
def capture():
    return lt.synthetic.make_capture(frames=_FRAMES, views=4, size=(96, 128), seed=0, background_frames=12)


@pytest.fixture(scope="module")
def detector(capture):
    config = lt.DetectorConfig(n_rays=600, max_candidates=256, top_k=8, crop_size_px=(8, 8), background_per_frame=6)
    return lt.Detector.fit(capture, range(_TRAIN), config, progress=False)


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


def test_score_matches_proposals(capture, detector):
    frames = capture.frames([_TRAIN])
    props = detector.propose(frames, masks=capture.true_masks([_TRAIN]))
    # Proposals carry the candidate point's score; score() at that point (no pose offset in default fits).
    scores = detector.score(frames, "head", props.position[:, 0])
    assert scores.shape == (1, detector.config.top_k)
    valid = props.valid[0, 0]
    torch.testing.assert_close(scores[0, valid].double(), props.log_ratio[0, 0, valid].double(), rtol=1e-4,
                               atol=1e-2)
    with pytest.raises(ValueError, match="limb_name"):
        detector.score(frames, "tail", props.position[:, 0])


def test_save_load_identical_and_refusals(capture, detector, tmp_path):
    path = tmp_path / "model.safetensors"
    detector.save(path)
    loaded = lt.Detector.load(path)
    frames = capture.frames([_TRAIN + 1])
    a, b = detector.propose(frames), loaded.propose(frames)
    for field in ("position", "axis", "rotation", "log_ratio", "train_index", "valid"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
    # Newer format version
    tensors = load_file(str(path))
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
    newer = tmp_path / "newer.safetensors"
    save_file(tensors, str(newer), metadata={**meta, "format_version": "99"})
    with pytest.raises(ValueError, match="newer.safetensors.*newer"):
        lt.Detector.load(newer)
    # Truncated
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.safetensors"):
        lt.Detector.load(cut)
    # Foreign safetensors file
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="foreign.safetensors.*not a limbtorch"):
        lt.Detector.load(foreign)
    # Missing tensor
    partial = tmp_path / "partial.safetensors"
    save_file({k: v for k, v in tensors.items() if not k.startswith("pose.head")}, str(partial), metadata=meta)
    with pytest.raises(ValueError, match="partial.safetensors"):
        lt.Detector.load(partial)
    assert json.loads(meta["limbs"]) == list(detector.limbs)


def test_without_background_needs_masks(capture, detector):
    bare = lt.Capture.from_tensors(capture.rig, capture.frames(list(range(12))),
                                   joints=capture.joints[:12], joint_names=capture.joint_names)
    det = lt.Detector.fit(bare, range(12), detector.config, progress=False)
    assert det.background is None
    with pytest.raises(ValueError, match="masks"):
        det.propose(capture.frames([3]))
    assert det.propose(capture.frames([3]), masks=capture.true_masks([3])).valid.any()
    with_bg = det.with_background(detector.background)
    assert with_bg.propose(capture.frames([3])).valid.any()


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


def test_pick_valid_keeps_valid_first():
    g = torch.Generator().manual_seed(0)
    points = torch.arange(30, dtype=torch.float64).reshape(1, 1, 10, 3)
    valid = torch.tensor([[[False, True, False, True, True, False, False, False, False, True]]])
    p, v = pick_valid(points, valid, 6, g)
    assert v.tolist() == [[[True] * 4 + [False] * 2]]
    assert sorted(p[0, 0, :4, 0].tolist()) == [3.0, 9.0, 12.0, 27.0]


def test_pick_compact_takes_a_uniform_subset_per_group():
    g = torch.Generator().manual_seed(0)
    group = torch.tensor([2, 0, 2, 2, 0, 2, 2])  # group 1 has none, group 2 more than k
    points = torch.arange(21, dtype=torch.float64).reshape(7, 3)
    p, v = pick_compact(group, points, 3, 4, g, shape=(1, 3))
    assert p.shape == (1, 3, 4, 3) and v.tolist() == [[[True, True, False, False], [False] * 4, [True] * 4]]
    assert sorted(p[0, 0, :2, 0].tolist()) == [3.0, 12.0] and (p[0, 1] == 0).all()
    assert set(p[0, 2, :, 0].tolist()) <= {0.0, 6.0, 9.0, 15.0, 18.0}
    # Uniform: over many draws each of the five points of group 2 is kept 4/5 of the time.
    kept = torch.zeros(7)
    for _ in range(2000):
        p, _ = pick_compact(group, points, 3, 4, g)
        kept += torch.isin(points[:, 0], p[2, :, 0]).double()
    assert ((kept[[0, 2, 3, 5, 6]] / 2000 - 0.8).abs() < 0.03).all()


def test_candidates_are_the_searchs_valid_points(capture, detector):
    # With room for all of them, the detector's candidates per frame and limb are exactly the valid points of
    # sample_candidates with the same draws (two frames: groups must not mix frames or limbs).
    det = detector.with_config(n_rays=40, max_candidates=40 * 200)
    masks = capture.true_masks([_TRAIN, _TRAIN + 3])
    points, valid = det._candidates(masks, torch.Generator().manual_seed(4))
    cand = lt.carving.sample_candidates(masks, det.rig, det.models.boxes, 40, det.config.step_m,
                                        torch.Generator().manual_seed(4), rays=det._ray_table())
    assert cand.valid.sum(-1).max() <= points.shape[2] and valid.sum() == cand.valid.sum() > 0
    for b in range(2):
        for limb in range(len(det.limbs)):
            got = torch.unique(points[b, limb][valid[b, limb]], dim=0)
            torch.testing.assert_close(got, torch.unique(cand.points[b, limb][cand.valid[b, limb]], dim=0),
                                       rtol=0, atol=0)


def test_batched_scores_equal_candidate_loop(capture, detector):
    from tests.reference_detector import score_candidates_loop

    frames = capture.frames([_TRAIN])
    images = lt.crops.to_float_images(frames)
    g = torch.Generator().manual_seed(0)
    masks = capture.true_masks([_TRAIN])
    cand = lt.carving.sample_candidates(masks, detector.rig, detector.models.boxes, 200, 0.05, g)
    points, valid = pick_valid(cand.points, cand.valid, 5, g)
    batched, _ = detector._score_points(images, points, valid)
    looped = score_candidates_loop(detector, images, points, valid)
    assert torch.equal(torch.isfinite(batched), torch.isfinite(looped)) and torch.isfinite(looped).any()
    ok = torch.isfinite(looped)
    torch.testing.assert_close(batched[ok].float(), looped[ok], rtol=1e-4, atol=0.5)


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


def test_review_findings_inconsistent_model_files_and_nan_frames(capture, detector, tmp_path):
    path = tmp_path / "nested" / "m.safetensors"
    detector.save(path)  # the folder is made, as Capture.save and propose do
    tensors, meta = load_file(path), None
    from safetensors import safe_open
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    for change in ({"limbs.boxes": tensors["limbs.boxes"][:3]},
                   {"limbs.boxes": tensors["limbs.boxes"].clone().fill_(math.nan)}):
        save_file({**tensors, **change}, str(tmp_path / "bad.safetensors"), metadata=meta)
        with pytest.raises(ValueError, match="bad.safetensors"):  # had loaded, then proposed for 4 of 7 limbs
            lt.Detector.load(tmp_path / "bad.safetensors")
    frames = capture.frames([_TRAIN]).float() / 255
    frames[0, 0, 0, 0, 0] = math.nan
    with pytest.raises(ValueError, match="frames"):
        detector.propose(frames, masks=torch.ones(1, 4, 96, 128, dtype=torch.bool))
    with pytest.raises(ValueError, match="frames"):
        detector.propose(capture.frames([_TRAIN]).float())  # 0-255 floats


def test_fit_limb_boxes_refuses_unseen_limbs_and_bad_margins():
    from limbtorch.training import fit_limb_boxes

    centres = torch.zeros(4, 2, 3)
    centres[:, 1] = math.nan
    with pytest.raises(ValueError, match=r"limbs \[1\]"):  # had given an inf box
        fit_limb_boxes(centres, 0.1)
    with pytest.raises(ValueError, match="margin_m"):
        fit_limb_boxes(torch.zeros(2, 2, 3), math.nan)
    with pytest.raises(ValueError, match="centres"):
        fit_limb_boxes(torch.zeros(3, 2), 0.1)


def test_load_checks_device_and_version(detector, tmp_path):
    from safetensors import safe_open

    path = tmp_path / "m.safetensors"
    detector.save(path)
    for device in ("banana", 3.5):
        with pytest.raises(ValueError, match="device"):
            lt.Detector.load(path, device=device)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device"):  # had been a bare AssertionError from torch
            lt.Detector.load(path, device="cuda")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    for version in ("0", "-5"):
        save_file(load_file(path), str(tmp_path / "v.safetensors"), metadata={**meta, "format_version": version})
        with pytest.raises(ValueError, match="format_version"):  # had loaded
            lt.Detector.load(tmp_path / "v.safetensors")
