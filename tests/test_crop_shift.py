"""DetectorConfig.crop_shift: the lower arms' crops taken off their centres, along the limb, in training and search;
proposals and scores still of limb centres."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import limbtorch as lt
from limbtorch.body import JOINT_NAMES, limb_poses
from limbtorch.training import _Part
from tests.conftest import SMALL_TRAIN

_SHIFT = 0.25


@pytest.fixture(scope="module")
def shifted(capture: lt.synthetic.SyntheticCapture, detector: lt.Detector) -> lt.Detector:
    """``detector``'s config with the lower arms' crops a quarter of their length toward the wrist, fitted the same
    way."""
    return lt.Detector.fit(capture, range(SMALL_TRAIN), replace(detector.config, crop_shift=_SHIFT), progress=False)


def _centred(det: lt.Detector) -> lt.Detector:
    """The same models read as if their crops were centred: scores at crop points, proposals at crop points."""
    return lt.Detector(replace(det.config, crop_shift=0.0), det.rig, det.background, det.models)


def test_training_crops_are_taken_along_the_limb_toward_the_distal_joint(capture, detector):
    config = replace(detector.config, crop_shift=_SHIFT)
    part, plain = _Part.of(capture, range(4), config), _Part.of(capture, range(4), detector.config)
    order = [capture.joint_names.index(n) for n in JOINT_NAMES]
    truth = limb_poses(capture.joints[:4][:, order].to(capture.rig.dtype), config.limbs)
    for i, name in enumerate(config.limbs):
        want = truth.centre[:, i] + (_SHIFT * truth.length[:, i])[:, None] * truth.axis[:, i] if "lower_arm" in name \
            else truth.centre[:, i]
        torch.testing.assert_close(part.poses.centre[:, i], want)
        torch.testing.assert_close(plain.poses.centre[:, i], truth.centre[:, i])
    assert config.crop_offsets == tuple(_SHIFT if "lower_arm" in n else 0.0 for n in config.limbs)


def test_proposals_are_the_crop_points_moved_back_along_their_pose_axes(capture, shifted):
    # With the rules that read the proposals' positions off, the shifted detector proposes its crop points (those of
    # the same models read as centred) moved back by crop_shift x the median training length along each pose axis.
    rules_off = dict(silhouette_cost=None, joint_sigma_m=None)
    frames = capture.frames([31, 33])
    got = shifted.with_config(**rules_off).propose(frames)
    at_crops = _centred(shifted).with_config(**rules_off).propose(frames)
    assert torch.equal(got.log_ratio, at_crops.log_ratio) and torch.equal(got.axis, at_crops.axis)
    shift = torch.tensor(shifted.config.crop_offsets, dtype=torch.float64) * shifted.limb_lengths.double()
    want = at_crops.position.double() - shift[:, None, None] * at_crops.axis.double()
    valid = got.valid
    torch.testing.assert_close(got.position.double()[valid], want[valid], atol=1e-6, rtol=0)
    lower = [i for i, n in enumerate(got.limbs) if "lower_arm" in n]
    moved = (got.position - at_crops.position).norm(dim=-1)[:, lower][valid[:, lower]]
    torch.testing.assert_close(moved, torch.full_like(moved, float(shift[lower[0]])), atol=1e-5, rtol=1e-4)


def test_scores_of_limb_centres_need_their_axes_and_are_taken_at_the_crop_points(capture, shifted):
    frames = capture.frames([32])
    g = torch.Generator().manual_seed(3)
    centres = capture.joints.new_zeros(1, len(shifted.limbs), 5, 3).double() + torch.rand(
        1, len(shifted.limbs), 5, 3, generator=g, dtype=torch.float64) * 0.2 + capture.joints[32].double().mean(0)
    axis = torch.nn.functional.normalize(torch.randn(1, len(shifted.limbs), 5, 3, generator=g, dtype=torch.float64),
                                         dim=-1)
    with pytest.raises(ValueError, match="axis"):
        shifted.score_limbs(frames, centres)
    with pytest.raises(ValueError, match="axis"):
        shifted.score_limbs(frames, centres, axis=axis[..., :2])
    shift = torch.tensor(shifted.config.crop_offsets, dtype=torch.float64) * shifted.limb_lengths.double()
    crops = centres + shift[:, None, None] * axis
    want = _centred(shifted).score_limbs(frames, crops)
    torch.testing.assert_close(shifted.score_limbs(frames, centres, axis=axis), want)
    limb = shifted.limbs.index("left_lower_arm")
    torch.testing.assert_close(shifted.score(frames, "left_lower_arm", centres[:, limb], axis=axis[:, limb]),
                               want[:, limb], rtol=1e-5, atol=1e-3)  # score's per-limb path rounds differently
    with pytest.raises(ValueError, match="axis"):
        shifted.score(frames, "left_lower_arm", centres[:, limb])
    head = shifted.limbs.index("head")  # a centred limb needs no axis
    torch.testing.assert_close(shifted.score(frames, "head", centres[:, head]), want[:, head], rtol=1e-5, atol=1e-3)


def test_the_shift_round_trips_and_older_files_read_as_centred(shifted, tmp_path):
    path = tmp_path / "shifted.safetensors"
    shifted.save(path)
    back = lt.Detector.load(path)
    assert back.config.crop_shift == _SHIFT and back.config.shifted_parts == ("lower_arm",)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    del config["crop_shift"], config["shifted_parts"]  # a file fitted before crops could be shifted
    older = tmp_path / "older.safetensors"
    save_file(load_file(path), str(older), metadata={**meta, "config": json.dumps(config)})
    assert lt.Detector.load(older).config.crop_shift == 0.0


@pytest.mark.parametrize("bad", [0.5, -0.5, float("nan"), True, "0.25"])
def test_crop_shift_refuses_what_is_not_a_share_of_the_length(bad):
    with pytest.raises(ValueError, match="crop_shift"):
        lt.DetectorConfig(crop_shift=bad)


def test_shifted_parts_refuses_unknown_parts():
    with pytest.raises(ValueError, match="shifted_parts"):
        lt.DetectorConfig(shifted_parts=("elbow",))
    with pytest.raises(TypeError, match="shifted_parts"):
        lt.DetectorConfig(shifted_parts="lower_arm")
    assert lt.DetectorConfig(crop_shift=-0.1, shifted_parts=["calf"]).crop_offsets[-1] == -0.1
