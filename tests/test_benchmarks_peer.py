"""The peer benchmark's triangulation against OpenCV's, and its scoring of exact keypoints (MediaPipe not needed)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import limbtorch as lt
from benchmarks import peer_mediapipe
from limbtorch.body import JOINT_NAMES, LIMB_NAMES


def _rig() -> lt.CameraRig:
    rig = lt.synthetic.make_rig(4, (480, 640)).to(dtype=torch.float64)
    dist = torch.tensor([[-0.2, 0.05, 0.001, -0.001, 0.0]] * 4, dtype=torch.float64)
    return lt.CameraRig(rig.K, dist, rig.R, rig.t, rig.image_size, rig.names)


def test_triangulate_matches_cv2_two_views() -> None:
    rig = _rig()
    points = torch.tensor([[0.3, -0.2, 1.0], [-0.5, 0.4, 1.6], [0.0, 0.0, 0.2]], dtype=torch.float64)
    pixels, _, valid = rig.project(points)  # (V, N, 2)
    assert valid.all()
    use = torch.zeros(1, 4, 3, dtype=torch.bool)
    use[:, :2] = True  # views 0 and 1 only; the others' pixels are ignored
    noisy = pixels.clone()
    noisy[:2] += torch.randn(2, 3, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    noisy[2:] = 0.0
    ours = peer_mediapipe.triangulate(rig, noisy[None], use)[0]  # (N, 3)
    projections, normalised = [], []
    for v in range(2):  # OpenCV: undistort to normalised coordinates, then DLT with [R | t]
        k, d = rig.K[v].numpy(), rig.dist[v].numpy()
        normalised.append(cv2.undistortPoints(noisy[v].numpy()[:, None], k, d,
                                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100,
                                                        1e-12))[:, 0].T)
        projections.append(np.hstack([rig.R[v].numpy(), rig.t[v].numpy()[:, None]]))
    homogeneous = cv2.triangulatePoints(projections[0], projections[1], normalised[0], normalised[1])
    theirs = (homogeneous[:3] / homogeneous[3]).T
    np.testing.assert_allclose(ours.numpy(), theirs, atol=1e-6)


def test_triangulate_exact_over_views_and_missing() -> None:
    rig = _rig()
    points = torch.tensor([[[0.1, 0.2, 1.2], [0.4, -0.3, 0.5]]], dtype=torch.float64)  # (T=1, N=2, 3)
    pixels, _, _ = rig.project(points)  # (1, V, N, 2)
    use = torch.ones(1, 4, 2, dtype=torch.bool)
    use[0, 1:, 1] = False  # point 1 seen by one view only: missing
    out = peer_mediapipe.triangulate(rig, pixels, use)
    torch.testing.assert_close(out[0, 0], points[0, 0], atol=1e-9, rtol=0)
    assert torch.isnan(out[0, 1]).all()


def test_peer_scores_of_exact_keypoints() -> None:
    """Keypoints projected from true joints score about 0 mm on the arms and calves; a view without a person
    (visibility 0) is left out; the head centre is the ears' midpoint (placed on the truth's here)."""
    rig = _rig()
    cap = lt.synthetic.make_capture(frames=3, seed=0, rig=rig, background_frames=0)
    joints = cap.joints.double()  # (T, J, 3)
    landmarks = torch.zeros(3, 33, 3, dtype=torch.float64)
    for name, index in peer_mediapipe._LANDMARKS.items():
        landmarks[:, index] = joints[:, JOINT_NAMES.index(name)]
    head = 0.5 * (joints[:, JOINT_NAMES.index("neck")] + joints[:, JOINT_NAMES.index("head_top")])
    landmarks[:, list(peer_mediapipe._EARS)] = head[:, None]
    pixels, _, _ = rig.project(landmarks)  # (T, V, 33, 2)
    visibility = torch.ones(3, 4, 33, dtype=torch.float64)
    visibility[:, 3] = 0.0
    scores = peer_mediapipe.peer_scores(rig, pixels, visibility, joints, LIMB_NAMES[:7]).as_dict()
    for limb in LIMB_NAMES[:7]:
        assert scores[limb]["best_error_mm"] == pytest.approx(0.0, abs=1e-3), limb
        assert scores[limb]["recall"] == 1.0
