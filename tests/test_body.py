"""Tests for limbtorch.body: joint/limb definitions and limb poses."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from limbtorch import body
from tests.conftest import assert_close


def _random_rotation(gen: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q.to(dtype)


def _bodies(frames: int, dtype: torch.dtype, device: torch.device, seed: int = 0) -> torch.Tensor:
    """(T, J, 3): standing bodies, jittered, rotated about z and moved (seeded CPU generator)."""
    gen = torch.Generator().manual_seed(seed)
    base = body.standing_joints(dtype=torch.float64)  # (J, 3)
    jitter = 0.03 * torch.randn(frames, *base.shape, generator=gen, dtype=torch.float64)
    yaw = torch.rand(frames, generator=gen, dtype=torch.float64) * 2 * math.pi
    c, s = yaw.cos(), yaw.sin()
    rz = torch.zeros(frames, 3, 3, dtype=torch.float64)
    rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1.0
    shift = torch.randn(frames, 1, 3, generator=gen, dtype=torch.float64) * torch.tensor([2.0, 2.0, 0.0])
    joints = torch.einsum("tij,tnj->tni", rz, base + jitter) + shift
    return joints.to(device=device, dtype=dtype)


def test_names_and_order():
    assert body.JOINT_NAMES[:3] == ("head_top", "neck", "nose")
    assert len(body.JOINT_NAMES) == len(set(body.JOINT_NAMES)) == 16
    # The paper's seven limbs first, in DESIGN.md order.
    assert body.PAPER_LIMB_NAMES == ("head", "left_upper_arm", "right_upper_arm", "left_lower_arm",
                                     "right_lower_arm", "left_calf", "right_calf")
    assert body.LIMB_NAMES[7:] == ("left_thigh", "right_thigh", "torso")
    assert tuple(lb.name for lb in body.LIMBS) == body.LIMB_NAMES
    for a, b in body.BONES:
        assert a in body.JOINT_NAMES and b in body.JOINT_NAMES


def test_limb_definitions():
    # Proximal/distal joints as in the brief.
    expected = {"head": ("neck", "head_top"), "left_calf": ("left_knee", "left_ankle"),
                "right_upper_arm": ("right_shoulder", "right_elbow"), "left_lower_arm": ("left_elbow", "left_wrist"),
                "right_thigh": ("right_hip", "right_knee"), "torso": ("pelvis", "neck")}
    for name, (prox, dist) in expected.items():
        lb = body.limb(name)
        assert (lb.proximal, lb.distal) == (prox, dist)
    # The paper's colours.
    assert body.limb("head").color == (0, 0, 0)
    assert body.limb("left_calf").color == (0, 255, 255)
    assert body.limb("right_calf").color == (0, 0, 255)
    assert body.limb("left_upper_arm").color == (0, 255, 0)
    assert body.limb("right_upper_arm").color == (255, 255, 0)
    assert body.limb("left_lower_arm").color == (255, 255, 255)
    assert len({lb.color for lb in body.LIMBS}) == len(body.LIMBS)
    for lb in body.LIMBS:
        assert 0 < lb.radius_distal_m < 0.3 and 0 < lb.radius_proximal_m < 0.3 and 0.1 < lb.length_m < 0.7
    with pytest.raises(dataclasses.FrozenInstanceError):
        body.limb("head").length_m = 1.0  # type: ignore[misc]


def test_nominal_lengths_match_standing_pose():
    joints = body.standing_joints(dtype=torch.float64)
    poses = body.limb_poses(joints)
    nominal = torch.tensor([lb.length_m for lb in body.LIMBS], dtype=torch.float64)
    assert ((poses.length - nominal).abs() < 0.02).all()  # nominal lengths within 2 cm of the standing skeleton
    assert joints[:, 2].min() >= 0 and abs(joints[0, 2].item() - 1.75) < 1e-12


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="limb"):
        body.limb("tail")
    with pytest.raises(ValueError, match="joint"):
        body.joint_index("tail")
    with pytest.raises(ValueError, match="limbs"):
        body.limb_poses(body.standing_joints(), limbs=())
    with pytest.raises(ValueError, match="height_m"):
        body.standing_joints(0.0)


def test_limb_poses_shapes(device, dtype):
    joints = _bodies(5, dtype, device)
    poses = body.limb_poses(joints)
    assert poses.limbs == body.LIMB_NAMES
    assert poses.centre.shape == (5, 10, 3) and poses.axis.shape == (5, 10, 3)
    assert poses.rotation.shape == (5, 10, 3, 3) and poses.length.shape == (5, 10)
    for x in (poses.centre, poses.axis, poses.rotation, poses.length):
        assert x.dtype == dtype and x.device == device
    sub = body.limb_poses(joints[0], limbs=["head", "torso"])
    assert sub.limbs == ("head", "torso") and sub.rotation.shape == (2, 3, 3)
    moved = poses.to(dtype=torch.float64)
    assert moved.centre.dtype == torch.float64


def test_limb_poses_values(device, dtype):
    joints = _bodies(7, dtype, device, seed=1)
    poses = body.limb_poses(joints)
    ends = body.limb_endpoints(joints)  # (T, L, 2, 3)
    seg = ends[:, :, 1] - ends[:, :, 0]
    # Axis points from proximal to distal joint and is a unit vector.
    assert_close(poses.axis, seg / seg.norm(dim=-1, keepdim=True))
    assert_close(poses.length, seg.norm(dim=-1))
    assert_close(poses.centre, ends.mean(-2))
    rot = poses.rotation
    eye = torch.eye(3, dtype=dtype, device=device).expand_as(rot)
    assert_close(rot.transpose(-1, -2) @ rot, eye)
    assert_close(torch.linalg.det(rot), torch.ones_like(poses.length))
    assert_close(rot[..., 2], poses.axis)
    # Head: e1 points at the nose side; every other limb's e2 points to the person's left.
    head = body.LIMB_NAMES.index("head")
    nose = joints[:, body.JOINT_NAMES.index("nose")] - joints[:, body.JOINT_NAMES.index("neck")]
    assert ((rot[:, head, :, 0] * nose).sum(-1) > 0).all()
    left = joints[:, body.JOINT_NAMES.index("left_hip")] - joints[:, body.JOINT_NAMES.index("right_hip")]
    assert ((rot[:, 1:, :, 1] * left[:, None]).sum(-1) > 0).all()
    # e2 of the head (the person's left) agrees with the hips.
    assert ((rot[:, head, :, 1] * left).sum(-1) > 0).all()


def test_standing_pose_frames():
    # Worked by hand: standing facing +y with left = -x: torso e1 = +y (forward), e2 = -x (left), e3 = +z;
    # a hanging calf has e3 ~ -z, e2 = -x (left) and e1 = e2 x e3 = (-x) x (-z) = -y (backward).
    poses = body.limb_poses(body.standing_joints(dtype=torch.float64))
    torso = poses.rotation[body.LIMB_NAMES.index("torso")]
    assert_close(torso, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64))
    calf = poses.rotation[body.LIMB_NAMES.index("left_calf")]
    assert calf[1, 0] < -0.99 and calf[0, 1] < -0.99 and calf[2, 2] < -0.99


def test_rotation_equivariance(dtype):
    joints = _bodies(3, dtype, torch.device("cpu"), seed=2)
    rot = _random_rotation(torch.Generator().manual_seed(3), dtype)
    shift = torch.tensor([0.3, -1.0, 2.0], dtype=dtype)
    a = body.limb_poses(joints)
    b = body.limb_poses(joints @ rot.T + shift)
    assert_close(b.rotation, rot @ a.rotation)
    assert_close(b.centre, a.centre @ rot.T + shift)


def test_batched_matches_loop(dtype):
    joints = _bodies(4, dtype, torch.device("cpu"), seed=4)
    batched = body.limb_poses(joints).rotation
    looped = torch.stack([body.limb_poses(j).rotation for j in joints])
    assert torch.equal(batched, looped)


def test_missing_joints_give_nan():
    joints = _bodies(2, torch.float64, torch.device("cpu"), seed=5)
    joints[0, body.JOINT_NAMES.index("nose")] = float("nan")
    joints[1, body.JOINT_NAMES.index("left_hip")] = float("nan")
    poses = body.limb_poses(joints)
    head, torso = body.LIMB_NAMES.index("head"), body.LIMB_NAMES.index("torso")
    assert poses.rotation[0, head].isnan().all() and poses.centre[0, head].isnan().all()
    assert not poses.rotation[0, torso].isnan().any()
    # A missing hip breaks the roll of every leg limb and the torso (and the left thigh's end).
    for name in ("left_thigh", "right_thigh", "left_calf", "right_calf", "torso"):
        assert poses.rotation[1, body.LIMB_NAMES.index(name)].isnan().all(), name
    assert not poses.rotation[1, head].isnan().any()
    # Every entry of a limb that needs a missing joint (for its roll too) is NaN.
    assert poses.length[1, body.LIMB_NAMES.index("right_calf")].isnan()


def test_joint_names_reorder():
    joints = _bodies(2, torch.float64, torch.device("cpu"), seed=6)
    perm = torch.randperm(len(body.JOINT_NAMES), generator=torch.Generator().manual_seed(0))
    names = [body.JOINT_NAMES[i] for i in perm]
    a = body.limb_poses(joints)
    b = body.limb_poses(joints[:, perm], joint_names=names)
    assert torch.equal(a.rotation, b.rotation)


def test_parallel_roll_reference_falls_back():
    joints = body.standing_joints(dtype=torch.float64).clone()
    # Left arm raised sideways: the shoulder line is parallel to the upper arm axis.
    sh = joints[body.JOINT_NAMES.index("left_shoulder")]
    joints[body.JOINT_NAMES.index("left_elbow")] = sh + torch.tensor([-0.3, 0.0, 0.0], dtype=torch.float64)
    poses = body.limb_poses(joints)
    rot = poses.rotation[body.LIMB_NAMES.index("left_upper_arm")]
    assert torch.isfinite(rot).all()
    assert_close(rot.T @ rot, torch.eye(3, dtype=torch.float64))


def test_bad_inputs():
    joints = body.standing_joints()
    with pytest.raises(TypeError, match="joints"):
        body.limb_poses(joints.numpy())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="joints"):
        body.limb_poses(joints.long())
    with pytest.raises(ValueError, match="joints"):
        body.limb_poses(joints[:, :2])
    with pytest.raises(ValueError, match="joints"):
        body.limb_poses(joints[:5])
    with pytest.raises(ValueError, match="joint_names"):
        body.limb_poses(joints, joint_names=["a"] * len(body.JOINT_NAMES))


def test_review_findings_nan_gradients_stay_on_missing_limbs_and_zero_length_limbs_are_nan():
    import limbtorch.body as body

    j = body.standing_joints()
    j[body.JOINT_NAMES.index("left_wrist")] = float("nan")
    j.requires_grad_()
    poses = body.limb_poses(j)
    ok = ~poses.length.isnan()
    (poses.axis[ok].sum() + poses.rotation[ok].sum() + poses.centre[ok].sum()).backward()
    assert torch.isfinite(j.grad).all()  # the shoulders and the elbow had NaN gradients
    j = body.standing_joints()
    j[body.JOINT_NAMES.index("left_elbow")] = j[body.JOINT_NAMES.index("left_shoulder")]
    poses = body.limb_poses(j, ["left_upper_arm", "head"])
    assert poses.rotation[0].isnan().all() and torch.isfinite(poses.rotation[1]).all()


def test_standing_joints_arguments():
    import limbtorch.body as body

    for height in (float("inf"), 0.0, True):
        with pytest.raises(ValueError, match="height_m"):
            body.standing_joints(height)
    with pytest.raises(TypeError, match="dtype"):
        body.standing_joints(dtype=torch.long)


def test_elbow_pairs_is_the_centres_distance_at_the_bend():
    # Centres a/2 and b/2 from the elbow: straight, (a + b) / 2; at a right angle, hypot(a, b) / 2; folded, |a - b| / 2.
    limbs = ("head", "left_upper_arm", "left_lower_arm", "right_upper_arm", "right_lower_arm")
    lengths = [0.25, 0.3, 0.24, 0.3, 0.24]
    for bend, want in ((0.0, 0.27), (90.0, math.hypot(0.3, 0.24) / 2), (180.0, 0.03)):
        got = body.elbow_pairs(limbs, lengths, bend)
        assert [(a, b) for a, b, _ in got] == [(1, 2), (3, 4)]
        assert all(abs(r - want) < 1e-9 for _, _, r in got), (bend, got)
    assert body.elbow_pairs(("head", "left_upper_arm", "right_lower_arm"), [0.2, 0.3, 0.24], 90.0) == []
    with pytest.raises(ValueError, match="lengths"):
        body.elbow_pairs(limbs, lengths[:2], 90.0)


def test_joint_pairs_are_the_limbs_meeting_at_a_joint_with_half_their_lengths():
    # The parent's distal joint is the child's proximal one: elbow, knee, neck; each limb in one pair at most.
    limbs = ("head", "left_upper_arm", "left_lower_arm", "right_lower_arm", "torso", "left_thigh", "left_calf")
    lengths = [0.26, 0.3, 0.24, 0.25, 0.5, 0.44, 0.42]
    assert body.joint_pairs(limbs, lengths) == [(1, 2, 0.15, 0.12), (4, 0, 0.25, 0.13), (5, 6, 0.22, 0.21)]
    assert body.joint_pairs(body.PAPER_LIMB_NAMES, [0.3] * 7) == [(1, 3, 0.15, 0.15), (2, 4, 0.15, 0.15)]
    assert body.joint_pairs(("head", "left_calf", "right_upper_arm"), [0.2, 0.4, 0.3]) == []  # no two meet
    with pytest.raises(ValueError, match="lengths"):
        body.joint_pairs(limbs, lengths[:3])
    for bad in (0.0, -0.3, math.nan, True):
        with pytest.raises(ValueError, match="lengths"):
            body.joint_pairs(limbs, [bad, *lengths[1:]])
