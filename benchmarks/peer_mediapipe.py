"""The peer a user would pick instead of limbtorch: MediaPipe Pose per view, triangulated over the views.

MediaPipe Pose (``mediapipe`` from PyPI, the ``peer`` extra; 0.10.14 works here), model complexity 1, one tracker
per camera run over the frames in order (video mode, as on a recorded trial). Each joint is triangulated by DLT
(float64, on undistorted normalised coordinates) over the views that see it with visibility >= 0.5; a joint seen by
fewer than two views is missing. Limb centres are the midpoints of their triangulated joints, as for the truth
(``limbtorch.body.limb_poses``); MediaPipe has no neck or head top, so its head centre is the midpoint of the ears
and its head axis runs from the shoulders' midpoint to the ears'. The peer's one estimate per limb and frame is
scored as a top-1 proposal by ``limbtorch.metrics.score_proposals`` (its recall is "within 100 mm").
"""

from __future__ import annotations

import time

import numpy as np
import torch
from torch import Tensor

import limbtorch as lt
from limbtorch.body import JOINT_NAMES, limb_poses
from limbtorch.metrics import LimbScores, score_proposals
from limbtorch.proposals import Proposals

__all__ = ["available", "mediapipe_keypoints", "peer_scores", "triangulate"]

VISIBILITY = 0.5  # a view counts for a joint when MediaPipe's visibility is at least this
# Our joints -> MediaPipe Pose landmark indices (the person's left and right, as ours).
_LANDMARKS = {"left_shoulder": 11, "right_shoulder": 12, "left_elbow": 13, "right_elbow": 14, "left_wrist": 15,
              "right_wrist": 16, "left_hip": 23, "right_hip": 24, "left_knee": 25, "right_knee": 26,
              "left_ankle": 27, "right_ankle": 28, "nose": 0}
_EARS = (7, 8)
_USED = (*_LANDMARKS.values(), *_EARS)


def available() -> str | None:
    """None when MediaPipe Pose can run here, else why not."""
    try:
        import mediapipe  # noqa: F401
    except ImportError as err:
        return f"mediapipe is not installed ({err}); pip install -e '.[peer]'"
    return None


def mediapipe_keypoints(frames: Tensor) -> tuple[Tensor, Tensor, float]:
    """MediaPipe Pose's landmarks in every view of consecutive frames.

    Args:
        frames: (T, V, 3, H, W) uint8 RGB, in time order.

    Returns:
        pixels: (T, V, 33, 2) float64 pixel coordinates (u, v) of the 33 landmarks (0 where no person was found).
        visibility: (T, V, 33) float64 in [0, 1] (0 where no person was found).
        ms_per_frame: MediaPipe's time per multi-view frame, milliseconds (every view, inference only).
    """
    import mediapipe as mp

    t, v, _, h, w = frames.shape
    pixels = np.zeros((t, v, 33, 2))
    visibility = np.zeros((t, v, 33))
    images = frames.permute(0, 1, 3, 4, 2).contiguous().numpy()  # (T, V, H, W, 3) RGB
    seconds = 0.0
    for view in range(v):
        with mp.solutions.pose.Pose(static_image_mode=False, model_complexity=1) as tracker:
            for i in range(t):
                start = time.perf_counter()
                found = tracker.process(images[i, view]).pose_landmarks
                seconds += time.perf_counter() - start
                if found is None:
                    continue
                marks = found.landmark
                pixels[i, view] = [(m.x * w, m.y * h) for m in marks]
                visibility[i, view] = [m.visibility for m in marks]
    return torch.from_numpy(pixels), torch.from_numpy(visibility), 1e3 * seconds / t


def triangulate(rig: lt.CameraRig, pixels: Tensor, use: Tensor) -> Tensor:
    """Linear (DLT) triangulation of points seen in several views.

    Args:
        rig: the V cameras.
        pixels: (T, V, N, 2) distorted pixel coordinates.
        use: (T, V, N) bool, which views count for each point.

    Returns:
        (T, N, 3) float64 world points, metres; NaN where fewer than two views count.
    """
    t, v, n, _ = pixels.shape
    rig64 = rig.to(dtype=torch.float64)
    view = torch.arange(v)[None, :, None].expand(t, v, n).reshape(-1)
    xy = rig64.undistort(view, pixels.reshape(-1, 2).double()).reshape(t, v, n, 2)  # normalised
    proj = torch.cat([rig64.R, rig64.t[:, :, None]], -1).cpu()  # (V, 3, 4)
    rows = torch.stack([xy[..., 0, None] * proj[None, :, None, 2] - proj[None, :, None, 0],
                        xy[..., 1, None] * proj[None, :, None, 2] - proj[None, :, None, 1]], 2)  # (T, V, 2, N, 4)
    rows = rows * use[:, :, None, :, None]  # views that do not count add no equations
    a = rows.permute(0, 3, 1, 2, 4).reshape(t, n, 2 * v, 4)
    homogeneous = torch.linalg.svd(a).Vh[..., -1, :]  # (T, N, 4): the null vector
    points = homogeneous[..., :3] / homogeneous[..., 3:]
    return torch.where((use.sum(1) >= 2)[..., None], points, torch.nan)


def peer_scores(rig: lt.CameraRig, pixels: Tensor, visibility: Tensor, truth_joints: Tensor,
                limbs: tuple[str, ...]) -> LimbScores:
    """The peer's per-limb figures against the truth.

    Args:
        rig: the V cameras.
        pixels, visibility: ``mediapipe_keypoints``' output, (T, V, 33, 2) and (T, V, 33).
        truth_joints: (T, J, 3) float64 true joints in ``JOINT_NAMES`` order, metres.
        limbs: L limb names to score.
    """
    index = torch.tensor(_USED)
    points = triangulate(rig, pixels[:, :, index], visibility[:, :, index] >= VISIBILITY)  # (T, len(_USED), 3)
    joints = torch.full((points.shape[0], len(JOINT_NAMES), 3), torch.nan, dtype=torch.float64)
    for k, name in enumerate(_LANDMARKS):
        joints[:, JOINT_NAMES.index(name)] = points[:, k]
    ears = points[:, len(_LANDMARKS):].mean(1)  # (T, 3); NaN unless both ears are triangulated
    shoulders = 0.5 * (joints[:, JOINT_NAMES.index("left_shoulder")] + joints[:, JOINT_NAMES.index("right_shoulder")])
    joints[:, JOINT_NAMES.index("neck")] = 2 * shoulders - ears  # so that the neck-head_top midpoint is the ears'
    joints[:, JOINT_NAMES.index("head_top")] = 3 * ears - 2 * shoulders  # ... and the axis shoulders -> ears
    joints[:, JOINT_NAMES.index("pelvis")] = 0.5 * (joints[:, JOINT_NAMES.index("left_hip")]
                                                    + joints[:, JOINT_NAMES.index("right_hip")])
    estimate = limb_poses(joints, limbs)
    truth = limb_poses(truth_joints, limbs)
    valid = torch.isfinite(estimate.centre).all(-1, keepdim=True)  # (T, L, 1)
    b, n_limbs = valid.shape[:2]
    proposals = Proposals(limbs, torch.nan_to_num(estimate.centre)[:, :, None],
                          torch.nan_to_num(estimate.axis)[:, :, None],
                          torch.eye(3, dtype=torch.float64).expand(b, n_limbs, 1, 3, 3),
                          torch.where(valid, 0.0, -torch.inf), torch.full((b, n_limbs, 1), -1), valid)
    return score_proposals(proposals, truth.centre, truth.axis)
