"""Metrics: errors, recall and left/right tolerance on hand-made proposals."""

from __future__ import annotations

import math

import pytest
import torch

import limbtorch as lt
from limbtorch.metrics import axis_error_deg, format_table, mirror_limb, score_proposals
from limbtorch.proposals import Proposals


def _one_frame(positions: list[list[float]], axes: list[list[float]], limbs=("left_calf", "right_calf")) -> Proposals:
    pos = torch.tensor(positions, dtype=torch.float64)[None, :, None]  # (1, L, 1, 3)
    axis = torch.tensor(axes, dtype=torch.float64)[None, :, None]
    n = len(limbs)
    return Proposals(tuple(limbs), pos, axis, torch.eye(3, dtype=torch.float64).expand(1, n, 1, 3, 3).clone(),
                     torch.zeros(1, n, 1, dtype=torch.float64), torch.zeros(1, n, 1, dtype=torch.int64),
                     torch.ones(1, n, 1, dtype=torch.bool))


def test_axis_error_worked_values():
    z, x = torch.tensor([0.0, 0, 1]), torch.tensor([1.0, 0, 0])
    assert axis_error_deg(z, z).item() == pytest.approx(0.0, abs=1e-3)
    assert axis_error_deg(z, x).item() == pytest.approx(90.0)
    assert axis_error_deg(z, -z).item() == pytest.approx(180.0)


def test_swapped_limbs_are_wrong_strict_right_tolerant():
    # Proposals for left and right calves placed exactly on each other's truth (0.3 m apart).
    truth = torch.tensor([[[0.0, 0.15, 0.25], [0.0, -0.15, 0.25]]], dtype=torch.float64)
    axes = torch.tensor([[[0.0, 0, -1], [0.0, 0.6, -0.8]]], dtype=torch.float64)
    p = _one_frame(truth[0].flip(0).tolist(), axes[0].flip(0).tolist())
    s = score_proposals(p, truth, axes)
    assert s.best_error_mm.tolist() == pytest.approx([300.0, 300.0])
    assert s.best_error_mm_tolerant.tolist() == pytest.approx([0.0, 0.0])
    assert s.recall.tolist() == [0.0, 0.0] and s.recall_tolerant.tolist() == [1.0, 1.0]
    assert s.axis_error_deg_tolerant.tolist() == pytest.approx([0.0, 0.0], abs=1e-3)
    assert "left_calf" in format_table(s)


def test_nearest_of_the_top_k_is_the_closest_valid_proposal_strict_and_tolerant():
    # Left calf: best proposal 0.2 m off, the 3rd 0.03 m off, the 2nd nearer (0.01 m) but not valid; right calf: its
    # proposals sit on the left calf's truth (nearest strict 0.3 m, tolerant 0).
    truth = torch.tensor([[[0.0, 0.15, 0.25], [0.0, -0.15, 0.25]]], dtype=torch.float64)
    left = [[0.2, 0.15, 0.25], [0.01, 0.15, 0.25], [0.0, 0.18, 0.25]]
    right = [[0.0, 0.15, 0.25], [0.0, 0.15, 0.25], [0.0, 0.15, 0.25]]
    pos = torch.tensor([left, right], dtype=torch.float64)[None]  # (1, L=2, K=3, 3)
    axis = torch.tensor([0.0, 0, -1], dtype=torch.float64).expand(1, 2, 3, 3).clone()
    valid = torch.tensor([[[True, False, True], [True, True, True]]])
    p = Proposals(("left_calf", "right_calf"), pos, axis, torch.eye(3, dtype=torch.float64).expand(1, 2, 3, 3, 3),
                  torch.tensor([[[3.0, 2.0, 1.0]] * 2], dtype=torch.float64), torch.zeros(1, 2, 3, dtype=torch.int64),
                  valid)
    s = score_proposals(p, truth, axis[:, :, 0])
    assert s.best_error_mm.tolist() == pytest.approx([200.0, 300.0])
    assert s.nearest_error_mm.tolist() == pytest.approx([30.0, 300.0])
    assert s.nearest_error_mm_tolerant.tolist() == pytest.approx([30.0, 0.0])
    assert s.as_dict()["left_calf"]["nearest_error_mm"] == pytest.approx(30.0)
    assert "nearest of top-3 mm" in format_table(s)
    single = score_proposals(_one_frame([[0.05, 0.15, 0.25], [0.0, -0.15, 0.25]], [[0.0, 0, -1]] * 2), truth,
                             axis[:, :, 0])  # K = 1: nearest = best
    assert torch.equal(single.nearest_error_mm, single.best_error_mm)


def test_missing_truth_is_excluded():
    truth = torch.tensor([[[0.0, 0, 0], [math.nan, math.nan, math.nan]]], dtype=torch.float64)
    axes = torch.tensor([[[0.0, 0, 1], [math.nan, math.nan, math.nan]]], dtype=torch.float64)
    p = _one_frame([[0.05, 0, 0], [0.0, 0, 0]], [[0.0, 0, 1], [0.0, 0, 1]])
    s = score_proposals(p, truth, axes)
    assert s.best_error_mm[0].item() == pytest.approx(50.0) and math.isnan(s.best_error_mm[1].item())
    assert s.frames.tolist() == [1.0, 0.0]


def test_mirror_names_and_bad_shapes():
    assert mirror_limb("left_upper_arm") == "right_upper_arm" and mirror_limb("head") == "head"
    p = _one_frame([[0.0, 0, 0], [0.0, 0, 0]], [[0.0, 0, 1], [0.0, 0, 1]])
    with pytest.raises(ValueError, match="centre"):
        score_proposals(p, torch.zeros(1, 3, 3), torch.zeros(1, 2, 3))


def test_median_error_is_inf_not_nan_when_most_frames_have_no_proposal():
    # Found in review: `limbtorch evaluate` printed nan (the no-truth marker) when the median fell between two
    # frames without a valid proposal (inf - inf).
    from limbtorch.metrics import _masked_median

    x = torch.tensor([[math.inf], [math.inf], [0.01], [math.inf]])
    assert _masked_median(x, torch.ones_like(x, dtype=torch.bool)).tolist() == [math.inf]
    assert _masked_median(x, torch.zeros_like(x, dtype=torch.bool)).isnan().all()
    assert _masked_median(torch.tensor([[1.0], [3.0]]), torch.ones(2, 1, dtype=torch.bool)).tolist() == [2.0]


def test_evaluate_capture_with_masks_from_elsewhere(capture, detector):
    from limbtorch.metrics import evaluate_capture

    test = [30, 31, 32]
    seen = []

    def true_masks(index, frames):
        seen.append(list(index))
        assert frames.shape[0] == len(index)
        return capture.true_masks(index)

    props, scores = evaluate_capture(detector, capture, test, progress=False, batch=2, masks=true_masks)
    assert seen == [[30, 31], [32]] and props.num_frames == 3 and props.valid.any()
    assert set(scores.as_dict()) == set(detector.limbs)
    with pytest.raises(TypeError, match="masks"):
        evaluate_capture(detector, capture, test, progress=False, masks=capture.true_masks([30]))
    bare = lt.Capture.from_tensors(capture.rig, capture.frames([0, 1]))
    with pytest.raises(ValueError, match="joints"):
        evaluate_capture(detector, bare, [0], progress=False)
