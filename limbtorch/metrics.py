"""Accuracy of proposals against ground truth: position and axis errors, recall@K, per-limb tables, and the
evaluation of a detector on a capture with 3D joints (``evaluate_capture``).

Every figure comes strict and left/right-tolerant: the tolerant one also accepts the mirror limb's truth
(left_calf for right_calf), since the paper reports left and right confused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor
from tqdm.auto import tqdm

from limbtorch._check import check_count, check_shape
from limbtorch.body import JOINT_NAMES, limb_poses, mirror_limb
from limbtorch.capture import Capture, frame_indices
from limbtorch.detector import Detector
from limbtorch.proposals import Proposals
from limbtorch.training import Silhouettes

__all__ = ["LimbScores", "axis_error_deg", "evaluate_capture", "format_table", "mirror_limb", "score_proposals"]


def axis_error_deg(pred: Tensor, true: Tensor) -> Tensor:
    """(*,) angle between (*, 3) unit axes, degrees (directed: proximal -> distal)."""
    cos = (torch.nn.functional.normalize(pred, dim=-1) * torch.nn.functional.normalize(true, dim=-1)).sum(-1)
    return torch.rad2deg(torch.arccos(cos.clamp(-1.0, 1.0)))


@dataclass(frozen=True)
class LimbScores:
    """Per-limb accuracy over the evaluated frames (NaN where a limb had no ground truth in any frame).

    limbs: L names. Each tensor below is (L,); `*_tolerant` also accepts the mirror limb.
    frames: frames with ground truth per limb.
    best_error_mm: median 3D distance of the best proposal to the true limb centre, mm.
    recall: share of frames whose top-K holds a proposal within ``radius_mm`` of the truth.
    axis_error_deg: median axis error of the best proposal, degrees.
    nearest_error_mm: median 3D distance of the nearest of the top-K proposals to the true limb centre, mm: how
        close the proposal set comes, which a tracker that weighs all K (not just the best) can use; the same as
        ``best_error_mm`` for K = 1.
    """

    limbs: tuple[str, ...]
    frames: Tensor
    best_error_mm: Tensor
    best_error_mm_tolerant: Tensor
    recall: Tensor
    recall_tolerant: Tensor
    axis_error_deg: Tensor
    axis_error_deg_tolerant: Tensor
    nearest_error_mm: Tensor
    nearest_error_mm_tolerant: Tensor
    radius_mm: float
    top_k: int

    def as_dict(self) -> dict[str, dict[str, float]]:
        """{limb: {figure: value}} with plain floats."""
        names = ("frames", "best_error_mm", "best_error_mm_tolerant", "recall", "recall_tolerant",
                 "axis_error_deg", "axis_error_deg_tolerant", "nearest_error_mm", "nearest_error_mm_tolerant")
        return {limb: {n: float(getattr(self, n)[i]) for n in names} for i, limb in enumerate(self.limbs)}


def score_proposals(proposals: Proposals, centre: Tensor, axis: Tensor, *, radius_mm: float = 100.0) -> LimbScores:
    """Score proposals against true limb centres and axes.

    Args:
        proposals: (B, L, K) proposals.
        centre: (B, L, 3) true limb centres, metres, in ``proposals.limbs`` order (NaN = missing).
        axis: (B, L, 3) true unit axes (NaN = missing).
        radius_mm: the recall radius.

    Returns:
        ``LimbScores``.
    """
    dims: dict[str, int] = {"B": proposals.num_frames, "L": len(proposals.limbs)}
    check_shape(centre, "B L 3", "centre", dims)
    check_shape(axis, "B L 3", "axis", dims)
    mirror = [proposals.limbs.index(mirror_limb(n)) if mirror_limb(n) in proposals.limbs else i
              for i, n in enumerate(proposals.limbs)]
    centre, axis = centre.to(proposals.position), axis.to(proposals.position)
    err_s, hit_s, ang_s, near_s = _limb_figures(proposals, centre, axis, radius_mm)
    err_m, hit_m, ang_m, near_m = _limb_figures(proposals, centre[:, mirror], axis[:, mirror], radius_mm)
    err_t, hit_t, ang_t = torch.fmin(err_s, err_m), torch.fmax(hit_s, hit_m), torch.fmin(ang_s, ang_m)
    near_t = torch.fmin(near_s, near_m)
    known = torch.isfinite(centre).all(-1) & torch.isfinite(axis).all(-1)  # (B, L)
    return LimbScores(
        proposals.limbs, known.sum(0).float(), _masked_median(err_s * 1000, known), _masked_median(err_t * 1000, known),
        _masked_mean(hit_s, known), _masked_mean(hit_t, known), _masked_median(ang_s, known),
        _masked_median(ang_t, known), _masked_median(near_s * 1000, known), _masked_median(near_t * 1000, known),
        radius_mm, proposals.top_k)


def _limb_figures(p: Proposals, centre: Tensor, axis: Tensor, radius_mm: float
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(B, L) best-proposal error (m), top-K hit (0/1), best-proposal axis error (deg), nearest proposal's error
    (m); inf where invalid."""
    dist = (p.position - centre[:, :, None]).norm(dim=-1)  # (B, L, K)
    dist = torch.where(p.valid, dist, dist.new_tensor(math.inf))
    best = dist[..., 0]
    hit = (dist <= radius_mm / 1000).any(-1).to(dist.dtype)
    ang = torch.where(p.valid[..., 0], axis_error_deg(p.axis[..., 0, :], axis), dist.new_tensor(180.0))
    return best, hit, ang, dist.amin(-1)


def _masked_median(x: Tensor, mask: Tensor) -> Tensor:
    """(L,) median over frames of (B, L) values where mask, NaN where none; inf values (no valid proposal) count
    as the largest (a median between two of them is inf, not the NaN of inf - inf)."""
    big = torch.finfo(torch.float64).max / 4
    filled = torch.where(mask, x.double().clamp_max(big), x.new_tensor(math.nan, dtype=torch.float64))
    median = torch.nanquantile(filled, 0.5, dim=0, interpolation="midpoint")
    return torch.where(median >= big, math.inf, median).to(x.dtype)


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """(L,) mean over frames of (B, L) values where mask, NaN where none."""
    count = mask.sum(0)
    total = torch.where(mask, x, torch.zeros_like(x)).sum(0)
    return torch.where(count > 0, total / count.clamp_min(1), x.new_tensor(math.nan))


def format_table(scores: LimbScores) -> str:
    """A Markdown table of the per-limb figures (strict / left-right tolerant)."""
    k, r = scores.top_k, int(scores.radius_mm)
    lines = [f"| limb | frames | best error mm | top-{k} within {r} mm | axis error deg | nearest of top-{k} mm |",
             "|---|---:|---:|---:|---:|---:|"]
    for limb, f in scores.as_dict().items():
        lines.append(f"| {limb} | {int(f['frames'])} | {f['best_error_mm']:.0f} / {f['best_error_mm_tolerant']:.0f} "
                     f"| {100 * f['recall']:.0f} % / {100 * f['recall_tolerant']:.0f} % "
                     f"| {f['axis_error_deg']:.1f} / {f['axis_error_deg_tolerant']:.1f} "
                     f"| {f['nearest_error_mm']:.0f} / {f['nearest_error_mm_tolerant']:.0f} |")
    return "\n".join(lines)


def evaluate_capture(detector: Detector, capture: Capture, frames: list[int], *, progress: bool = True,
                     batch: int = 10, masks: Silhouettes | None = None
                     ) -> tuple[Proposals, LimbScores]:
    """Propose on ``frames`` (``batch`` at a time) and score against the capture's joints.

    Args:
        masks: silhouettes from elsewhere: called with a batch's frame indices and its frames (B, V, 3, H, W),
            returns (B, V, H, W) bool; default: the detector's background model.
    """
    if not isinstance(detector, Detector):
        raise TypeError(f"detector: expected a Detector, got {type(detector).__name__}")
    if not isinstance(capture, Capture):
        raise TypeError(f"capture: expected a Capture, got {type(capture).__name__}")
    frames = frame_indices(frames, len(capture), "frames")
    if not frames:
        raise ValueError("frames: expected at least one frame to evaluate, got none")
    check_count(batch, "batch")
    if capture.joints is None or capture.joint_names is None:
        raise ValueError("capture: evaluation needs 3D joints (capture.joints is None)")
    missing = [n for n in JOINT_NAMES if n not in capture.joint_names]
    if missing:
        raise ValueError(f"capture: joints lack {missing}")
    if masks is not None and not callable(masks):
        raise TypeError(f"masks: expected a callable (frame indices, frames) -> masks, got {type(masks).__name__}")
    parts = []
    for start in tqdm(range(0, len(frames), batch), desc="propose", disable=not progress, unit="batch"):
        index = frames[start : start + batch]
        raw = capture.frames(index)
        parts.append(detector.propose(raw, None if masks is None else masks(index, raw)))
    props = Proposals.cat(parts)
    order = [capture.joint_names.index(n) for n in JOINT_NAMES]
    truth = limb_poses(capture.joints[frames][:, order].double(), props.limbs)
    return props, score_proposals(props, truth.centre, truth.axis)
