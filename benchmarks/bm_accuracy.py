"""Detector accuracy on the built-in capture: fit on frames 0-499, propose on 500-599, per limb: median 3D error
of the best proposal (mm), share of frames whose top-25 holds a proposal within 100 mm, median axis error of
the best proposal (degrees), each strict and left/right-tolerant; for subject seed 0 and a second subject
(seed 1) fitted and tested the same way. Targets (issue): best-proposal median <= 40 mm head, <= 60 mm calves,
<= 80 mm upper arms, <= 100 mm lower arms; top-25 within 100 mm in >= 95 % of frames for head and calves,
>= 85 % for arms; axis error <= 15 deg head and calves, <= 25 deg arms.
"""

from __future__ import annotations

import limbtorch as lt
from benchmarks._detector_setup import capture, fitted_detector
from benchmarks.harness import Metric
from limbtorch.metrics import evaluate_capture

__all__ = ["cases"]

_GROUP = "accuracy"
_TARGET_MM = {"head": 40, "left_calf": 60, "right_calf": 60, "left_upper_arm": 80, "right_upper_arm": 80,
              "left_lower_arm": 100, "right_lower_arm": 100}


def _accuracy(seed: int, frames: int, train: int) -> dict[str, float | str]:
    cap = capture(seed=seed, frames=frames)
    det = fitted_detector(cap, range(train), lt.DetectorConfig(), f"seed{seed}-{frames}")
    _, scores = evaluate_capture(det, cap, list(range(train, frames)), progress=False)
    out: dict[str, float | str] = {}
    met = 0
    for limb, f in scores.as_dict().items():
        short = limb.replace("left_", "L_").replace("right_", "R_")
        out[f"{short}_best_mm"] = round(f["best_error_mm"], 1)
        out[f"{short}_best_mm_lr"] = round(f["best_error_mm_tolerant"], 1)
        out[f"{short}_top25_100mm"] = round(f["recall"], 3)
        out[f"{short}_top25_100mm_lr"] = round(f["recall_tolerant"], 3)
        out[f"{short}_axis_deg"] = round(f["axis_error_deg"], 1)
        out[f"{short}_axis_deg_lr"] = round(f["axis_error_deg_tolerant"], 1)
        arm = "arm" in limb
        met += (f["best_error_mm"] <= _TARGET_MM[limb]) + (f["recall"] >= (0.85 if arm else 0.95)) + (
            f["axis_error_deg"] <= (25 if arm else 15))
    out["strict_targets_met"] = f"{met}/{3 * len(_TARGET_MM)}"
    return out


def cases(quick: bool) -> list[Metric]:
    """Accuracy of subjects 0 and 1 (quick: a 120-frame capture, fit on 100)."""
    frames, train = (120, 100) if quick else (600, 500)
    return [Metric(_GROUP, f"seed{seed}", lambda s=seed: _accuracy(s, frames, train),
                   {"frames": frames, "train": f"0-{train - 1}", "test": f"{train}-{frames - 1}", "views": 4,
                    "size": [480, 640]}) for seed in (0, 1)]
