"""Cameras, CPU: ``CameraRig.project`` against ``cv2.projectPoints`` looped over views, and ``CameraRig.rays``
(Newton undistortion to world rays) against ``cv2.undistortPoints`` looped over views on the same pixel count,
4 views x 1 M points, on a Utrecht-like rig (cam1's intrinsics and strong barrel distortion). OpenCV's default
undistortion is 5 fixed-point steps without a convergence test; ``_converged`` iterates to COUNT+EPS (50, 1e-9).
The metric is each undistortion's reprojection error (px) on pixels inside the distortion fold. Note that
``cv2.projectPoints`` called from Python always also computes its (2N, 15) Jacobian, which the baseline includes.

Four cameras on a 4 m circle look at the origin; points are uniform in a 2 m box in front of all of them, pixels
uniform over each image (the corners beyond the fold included).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from kornia.geometry.calibration import distort_points, undistort_points

from benchmarks.harness import Case, Metric
from limbtorch.cameras import CameraRig, look_at

__all__ = ["cases", "utrecht_like_rig"]

_GROUP = "cameras"
# Utrecht cam1 (../shared/data/utrecht/cam1/config.xml): fx, fy, cx, cy and (k1, k2, p1, p2, k3)
_FX, _FY, _CX, _CY = 490.756439, 493.263580, 334.690674, 222.398880
_DIST = (-0.368704915, 0.203186616, 3.26540467e-04, 1.78072587e-05, -0.0712014362)
_SIZE = (486, 644)  # (H, W)
_CONVERGED = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-9)


def utrecht_like_rig(views: int = 4, *, seed: int = 0, dtype: torch.dtype = torch.float32) -> CameraRig:
    """V cameras with Utrecht's intrinsics (focal lengths jittered by a few %) on a 4 m circle, facing the origin."""
    g = torch.Generator().manual_seed(seed)
    angle = torch.arange(views, dtype=torch.float64) * (2 * torch.pi / views)  # (V,)
    eye = torch.stack([4 * angle.cos(), 4 * angle.sin(), torch.full_like(angle, 1.5)], -1)  # (V, 3)
    target = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(views, 3)
    R, t = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    scale = 1 + 0.03 * torch.rand(views, generator=g, dtype=torch.float64)  # (V,)
    K = torch.zeros(views, 3, 3, dtype=torch.float64)
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = _FX * scale, _FY * scale, _CX, _CY, 1.0
    dist = torch.tensor(_DIST, dtype=torch.float64).expand(views, 5).clone()
    return CameraRig(K, dist, R, t, torch.tensor(_SIZE)).to(dtype=dtype)


def _numpy_cameras(rig: CameraRig) -> list[tuple[np.ndarray, ...]]:
    """Per view (rvec, t, K, dist) as float64 numpy arrays, R through cv2.Rodrigues."""
    out = []
    for K, dist, R, t in zip(rig.K.double().numpy(), rig.dist.double().numpy(), rig.R.double().numpy(),
                             rig.t.double().numpy(), strict=True):
        out.append((cv2.Rodrigues(R)[0], t, K, dist))
    return out


def _undistort_accuracy(rig64: CameraRig, view: torch.Tensor, pixels: torch.Tensor) -> dict[str, float | str]:
    """Max and 99th-percentile reprojection error (px) of each undistortion, on pixels inside the fold.

    The error is that of kornia's forward model ``distort_points`` (the one ``project`` uses) applied to each
    method's undistorted normalised point; all in float64 on a float64 rig.
    """
    pix64 = pixels.double()
    _, _, valid = rig64.rays(view, pix64, return_valid=True)
    view, pix64 = view[valid], pix64[valid]
    cams = _numpy_cameras(rig64)
    eye = torch.eye(3, dtype=torch.float64)[None]  # (1, 3, 3)

    def reproj(xy: torch.Tensor) -> torch.Tensor:  # (N, 2) normalised -> (N,) px error of the forward model
        return (distort_points(xy[:, None], rig64.K[view], rig64.dist[view], eye)[:, 0] - pix64).norm(dim=-1)

    def cv2_loop(criteria: tuple | None) -> torch.Tensor:
        out = torch.empty_like(pix64)
        for v, (_, _, K, dist) in enumerate(cams):  # loop over views: OpenCV takes one camera per call
            sel = view == v
            src = pix64[sel].numpy().reshape(-1, 1, 2)
            res = cv2.undistortPoints(src, K, dist) if criteria is None else cv2.undistortPoints(
                src, K, dist, criteria=criteria)
            out[sel] = torch.from_numpy(res.reshape(-1, 2))
        return out

    kornia = undistort_points(pix64[:, None], rig64.K[view], rig64.dist[view], new_K=eye)[:, 0]
    errors = {"ours_newton": reproj(rig64.undistort(view, pix64)), "cv2_default_5_iters": reproj(cv2_loop(None)),
              "cv2_converged": reproj(cv2_loop(_CONVERGED)), "kornia_default_5_iters": reproj(kornia)}
    out: dict[str, float | str] = {"pixels_inside_fold": float(valid.sum()), "pixels": float(len(valid))}
    for name, err in errors.items():
        out[f"{name}_max_px"] = float(err.max())
        out[f"{name}_p99_px"] = float(err.quantile(0.99)) if err.numel() <= 16_000_000 else float("nan")
    return out


def cases(quick: bool) -> list[Case | Metric]:
    """4 views x 1 M points (10 k with ``quick``), float32, CPU."""
    views, n = 4, (10_000 if quick else 1_000_000)
    rig = utrecht_like_rig(views, dtype=torch.float32)
    rig64 = rig.to(dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    points = torch.rand(n, 3, generator=g) * torch.tensor([2.0, 2.0, 2.0]) - torch.tensor([1.0, 1.0, 0.0])  # (N, 3)
    points64 = points.double()
    points_np = points.numpy()  # float32 (N, 3): cv2.projectPoints computes in float64 internally
    cams = _numpy_cameras(rig)
    hw = torch.tensor(_SIZE[::-1], dtype=torch.float32)  # (W, H)
    pixels = torch.rand(views * n, 2, generator=g) * hw - 0.5  # (V*N, 2) uniform over each image
    view = torch.arange(views).repeat_interleave(n)  # (V*N,)
    pixels_np = [p.numpy().reshape(-1, 1, 2) for p in pixels.view(views, n, 2)]  # per view (N, 1, 2) float32

    def cv2_project() -> None:
        for rvec, t, K, dist in cams:  # the loop over views is the OpenCV baseline
            cv2.projectPoints(points_np, rvec, t, K, dist)

    def cv2_undistort(criteria: tuple | None = None) -> None:
        for (_, _, K, dist), src in zip(cams, pixels_np, strict=True):
            if criteria is None:
                cv2.undistortPoints(src, K, dist)
            else:
                cv2.undistortPoints(src, K, dist, criteria=criteria)

    params = {"views": views, "points": n, "dtype": "float32", "device": "cpu"}
    reps_fast, reps_slow = 5, 3
    sub = slice(0, min(n, 50_000))
    sub_view = torch.arange(views).repeat_interleave(sub.stop)
    sub_pixels = pixels.view(views, n, 2)[:, sub].reshape(-1, 2)
    return [
        Case(_GROUP, "cv2_projectPoints_loop", cv2_project, params, items=views * n, repeats=reps_fast),
        Case(_GROUP, "project", lambda: rig.project(points), params, reference="cv2_projectPoints_loop",
             items=views * n, repeats=reps_fast),
        Case(_GROUP, "project_float64", lambda: rig64.project(points64), {**params, "dtype": "float64"},
             reference="cv2_projectPoints_loop", items=views * n, repeats=reps_fast),
        Case(_GROUP, "cv2_undistortPoints_loop", cv2_undistort, {**params, "iterations": "5 (default)"},
             items=views * n, repeats=reps_fast),
        Case(_GROUP, "cv2_undistortPoints_converged_loop", lambda: cv2_undistort(_CONVERGED),
             {**params, "criteria": "COUNT+EPS 50, 1e-9"}, reference="cv2_undistortPoints_loop", items=views * n,
             repeats=reps_slow),
        Case(_GROUP, "rays", lambda: rig.rays(view, pixels), params, reference="cv2_undistortPoints_loop",
             items=views * n, repeats=reps_slow),
        Metric(_GROUP, "undistort_reprojection_error",
               lambda: _undistort_accuracy(utrecht_like_rig(views, dtype=torch.float64), sub_view, sub_pixels),
               {"views": views, "pixels_per_view": sub.stop, "dtype": "float64", "distortion": "Utrecht cam1"}),
    ]
