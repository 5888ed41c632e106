"""Nearest-neighbour pose lookup against a brute-force float64 loop; line-of-sight frames and the chordal mean."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from limbtorch.cameras import look_at
from limbtorch.pose import (
    PoseBank,
    PoseTable,
    composite_proposals,
    fuse_rotations,
    lookup_poses,
    nearest_pose,
    nearest_poses,
    person_left,
    pooled_axis,
    ray_frames,
    view_proposals,
    view_rotations,
)
from tests import reference


def _table(m: int = 50, j: int = 6, seed: int = 0) -> PoseTable:
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(m, 3, generator=g, dtype=torch.float64), dim=-1)
    return PoseTable(torch.randn(m, j, generator=g, dtype=torch.float64), axis,
                     torch.eye(3, dtype=torch.float64).expand(m, 3, 3).clone(), torch.zeros(m, 3, dtype=torch.float64),
                     torch.arange(m) * 2)


def test_nearest_matches_loop():
    table = _table()
    g = torch.Generator().manual_seed(1)
    query = torch.randn(4, 7, 6, generator=g, dtype=torch.float64)
    idx = nearest_pose(query, table)
    assert idx.shape == (4, 7) and idx.dtype == torch.int64
    for q, i in zip(query.reshape(-1, 6), idx.flatten(), strict=True):
        best = min(range(50), key=lambda m: float(((q - table.coefficients[m]) ** 2).sum()))
        assert int(i) == best


def test_nearest_is_exact_for_close_points():
    # Far from the origin, nearly equal points: the matmul form of cdist (pytorch #42479) can pick the wrong one.
    base = torch.full((1, 64), 1000.0, dtype=torch.float32)
    coeffs = torch.cat([base, base + 1e-2, base + 2e-2])
    table = PoseTable(coeffs, torch.zeros(3, 3), torch.eye(3).expand(3, 3, 3).clone(), torch.zeros(3, 3),
                      torch.arange(3))
    assert nearest_pose(base + 1.1e-2, table).item() == 1


def test_bad_arguments():
    with pytest.raises(ValueError, match="coefficients"):
        nearest_pose(torch.zeros(3, 5, dtype=torch.float64), _table())
    with pytest.raises(ValueError, match="axis"):
        PoseTable(torch.zeros(4, 2), torch.zeros(3, 3), torch.zeros(4, 3, 3), torch.zeros(4, 3), torch.arange(4))
    with pytest.raises(ValueError, match="at least one"):
        PoseTable(torch.zeros(0, 2), torch.zeros(0, 3), torch.zeros(0, 3, 3), torch.zeros(0, 3),
                  torch.zeros(0, dtype=torch.int64))


def test_state_roundtrip():
    table = _table()
    again = PoseTable.from_state_dict(table.state_dict())
    assert torch.equal(again.coefficients, table.coefficients) and torch.equal(again.frame, table.frame)


def test_review_findings_nan_rows_and_queries():
    import math

    from limbtorch.pose import PoseTable, nearest_pose

    c = torch.arange(15.0).reshape(5, 3)
    args = (torch.zeros(5, 3), torch.eye(3).repeat(5, 1, 1), torch.zeros(5, 3), torch.arange(5))
    bad = c.clone()
    bad[4] = math.nan
    with pytest.raises(ValueError, match="coefficients"):  # the NaN row had been every query's nearest
        PoseTable(bad, *args)
    with pytest.raises(TypeError, match="frame"):
        PoseTable(c, *args[:3], torch.arange(5.0))
    table = PoseTable(c, *args)
    query = torch.tensor([[0.0, 1.0, 2.1], [math.nan, 0.0, 0.0]])
    assert nearest_pose(query, table).tolist() == [0, -1]  # a NaN query had matched example 0


def _limb_table(m: int, j: int, g: torch.Generator) -> PoseTable:
    axis = torch.nn.functional.normalize(torch.randn(m, 3, generator=g), dim=-1)
    return PoseTable(torch.randn(m, j, generator=g), axis, torch.eye(3).expand(m, 3, 3).clone(), torch.zeros(m, 3),
                     torch.arange(m) * 10)


def test_lookup_poses_matches_a_loop_per_limb():
    # Tables of different sizes (M) and widths (J): the bank pads both; each limb's queries find the nearest of
    # its own examples, as a loop over rows does.
    g = torch.Generator().manual_seed(4)
    tables = [_limb_table(5, 3, g), _limb_table(9, 2, g), _limb_table(1, 4, g)]
    bank = PoseBank.stack(tables)
    assert bank.coefficients.shape == (3, 9, 4) and bank.count.tolist() == [5, 9, 1]
    query = torch.randn(2, 3, 6, 4, generator=g)  # (B, L, K, J)
    for limb, table in enumerate(tables):
        query[:, limb, :, table.coefficients.shape[1]:] = 0  # columns past the limb's own J are zero
    query[1, 0, 2, 0] = math.nan
    got = lookup_poses(query, bank)  # (B, L, K)
    for b in range(2):
        for limb, table in enumerate(tables):
            j = table.coefficients.shape[1]
            for k in range(6):
                q = query[b, limb, k, :j]
                want = reference.nearest_pose_loop(q.tolist(), table.coefficients) if q.isfinite().all() else -1
                assert int(got[b, limb, k]) == want
                if want >= 0:
                    assert int(bank.frame[limb, want]) == int(table.frame[want])
    with pytest.raises(ValueError, match="coefficients"):
        lookup_poses(query[..., :3], bank)
    with pytest.raises(ValueError, match="tables"):
        PoseBank.stack([])



# --------------------------------------------------------------------------------------- pose from any view
def _rz(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _rig(angle: float = 0.0):
    """Three cameras around the origin looking at it, the whole rig turned by ``angle`` about z."""
    eye = torch.tensor([[3.0, 0.0, 1.5], [0.0, 3.0, 1.2], [-2.5, -1.0, 2.0]], dtype=torch.float64) @ _rz(angle).T
    R, t = look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    return R, -(R.transpose(1, 2) @ t[..., None])[..., 0]


def test_ray_frames_are_the_camera_axes_on_the_optical_axis_and_turn_with_the_scene():
    R, centers = _rig()
    on_axis = centers + 2.0 * R[:, 2, :]  # 2 m along each camera's optical axis
    frames = ray_frames(centers, R, on_axis)  # (V, V, 3, 3): point p seen by view v
    for v in range(3):
        torch.testing.assert_close(frames[v, v], R[v].T)  # the camera's own axes (columns), world coordinates
    point = torch.tensor([[0.3, -0.2, 1.0]], dtype=torch.float64)
    f = ray_frames(centers, R, point)[0]  # (V, 3, 3)
    torch.testing.assert_close(f.transpose(-1, -2) @ f, torch.eye(3, dtype=torch.float64).expand(3, 3, 3))
    assert torch.allclose(torch.linalg.det(f), torch.ones(3, dtype=torch.float64))
    # The scene turned by 40 degrees about z: each frame turns with it, so a limb's rotation relative to the
    # line of sight (what a view's crop shows) is unchanged, and the pose from any view turns with the person.
    R2, centers2 = _rig(math.radians(40))
    f2 = ray_frames(centers2, R2, point @ _rz(math.radians(40)).T)[0]
    torch.testing.assert_close(f2, _rz(math.radians(40)) @ f)


def test_fuse_rotations_is_the_chordal_mean():
    g = torch.Generator().manual_seed(0)
    base = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    base = base * torch.linalg.det(base).sign()
    noisy = torch.stack([base @ torch.linalg.matrix_exp(torch.tensor(
        [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=torch.float64)) for w in
        0.1 * torch.randn(5, 3, generator=g, dtype=torch.float64)])  # (5, 3, 3) about 6 degrees from base
    weights = torch.tensor([1.0, 2.0, 0.5, 1.0, 0.0], dtype=torch.float64)
    fused = fuse_rotations(noisy, weights)
    u, _, vt = np.linalg.svd((weights.numpy()[:, None, None] * noisy.numpy()).sum(0))  # float64 numpy reference
    want = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    np.testing.assert_allclose(fused.numpy(), want, atol=1e-12)
    assert float(torch.linalg.matrix_norm(fused - base)) < 0.15
    torch.testing.assert_close(fuse_rotations(base.expand(3, 3, 3), torch.ones(3, dtype=torch.float64)), base)
    torch.testing.assert_close(fuse_rotations(noisy, torch.zeros(5, dtype=torch.float64)),
                               torch.eye(3, dtype=torch.float64))


def test_pooled_axis_is_the_views_sum_and_their_agreement():
    left = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    tilt = torch.nn.functional.normalize(torch.tensor([0.2, 1.0, 0.1], dtype=torch.float64), dim=0)
    cases = torch.stack([torch.stack([left, tilt, left, -left]),  # one view of four flipped
                         torch.stack([left, left, -left, -left]),  # two against two: no agreement
                         torch.stack([left, -left, 0.5 * left, left]),  # view 1 without an estimate; a short mean
                         torch.stack([left, -left, -left, -left])])  # one view with an estimate: none
    found = torch.tensor([[True] * 4, [True] * 4, [True, False, True, True], [True, False, False, False]])
    axis, agreement = pooled_axis(cases, found)
    torch.testing.assert_close(agreement, torch.stack([(left + tilt).norm() / 4, torch.tensor(0.0).double(),
                                                       torch.tensor(2.5 / 3).double(), torch.tensor(0.0).double()]))
    torch.testing.assert_close(axis[0], torch.nn.functional.normalize(left + tilt, dim=0))
    torch.testing.assert_close(axis[2], left)
    g = torch.Generator().manual_seed(1)  # random frames against a naive float64 loop
    axes = torch.randn(200, 5, 3, generator=g, dtype=torch.float64)
    axes = axes / axes.norm(dim=-1, keepdim=True) * torch.rand(200, 5, 1, generator=g, dtype=torch.float64)
    found = torch.rand(200, 5, generator=g) < 0.8
    axis, agreement = pooled_axis(axes, found)
    for b in range(200):
        a, f = axes[b].numpy(), found[b].numpy()
        total = a[f].sum(0) if f.any() else np.zeros(3)
        want = np.linalg.norm(total) / f.sum() if f.sum() >= 2 else 0.0
        np.testing.assert_allclose(float(agreement[b]), want, atol=1e-12)
        if want > 0:
            np.testing.assert_allclose(axis[b].numpy(), total / np.linalg.norm(total), atol=1e-12)
    with pytest.raises(ValueError, match="found"):
        pooled_axis(axes, found[:, :4])
    with pytest.raises(TypeError, match="found"):
        pooled_axis(axes, found.double())
    with pytest.raises(ValueError, match="axes"):
        pooled_axis(axes[0], found[0])


def test_nearest_poses_are_the_k_nearest_of_a_loop():
    g = torch.Generator().manual_seed(2)
    m, j = 60, 5
    table = PoseTable(torch.randn(m, j, generator=g, dtype=torch.float64), torch.zeros(m, 3, dtype=torch.float64),
                      torch.eye(3, dtype=torch.float64).expand(m, 3, 3), torch.zeros(m, 3, dtype=torch.float64),
                      torch.arange(m))
    query = torch.randn(3, 4, j, generator=g, dtype=torch.float64)
    query[1, 2, 0] = float("nan")  # a query that is not finite
    near = nearest_poses(query, table, 7)
    assert near.shape == (3, 4, 7) and near.dtype == torch.int64
    for q in np.ndindex(3, 4):
        if q == (1, 2):
            assert (near[q] == -1).all()
            continue
        distance = np.linalg.norm(table.coefficients.numpy() - query[q].numpy(), axis=-1)
        np.testing.assert_array_equal(near[q].numpy(), np.argsort(distance, kind="stable")[:7])
    assert nearest_poses(query, table, 1)[..., 0].tolist() == [
        [-1 if (a, b) == (1, 2) else int(nearest_pose(query[a, b], table)) for b in range(4)] for a in range(3)]
    assert nearest_poses(query, table, 500).shape[-1] == m  # at most M
    assert nearest_poses(query[:, :0], table, 3).shape == (3, 0, 3)  # no queries
    for bad, error in ((0, ValueError), (-1, ValueError), (2.0, TypeError), (True, TypeError)):
        with pytest.raises(error, match="k"):
            nearest_poses(query, table, bad)


def test_person_left_turns_each_views_neighbours_to_the_world_and_pools_the_views_that_see():
    # Two training crops, the person's left along +x of the sight frame in one and -x in the other; every view's
    # crop is nearest the first, so each view sees the left along its own sight frame's x axis.
    columns = torch.eye(3, dtype=torch.float64)[:, [2, 0, 1]]  # the second column (the left) is x
    rot = torch.stack([columns, -columns])
    table = PoseTable(torch.tensor([[0.0, 0.0], [10.0, 0.0]], dtype=torch.float64), rot[..., 2], rot,
                      torch.zeros(2, 3, dtype=torch.float64), torch.arange(2))
    left_world = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    # sight frames (B=2, V=3) whose x axis is the world's +y in views 0, 1 and -y in view 2
    sight = torch.eye(3, dtype=torch.float64)[[1, 0, 2]].T.expand(2, 3, 3, 3).clone()
    sight[:, 2] = -sight[:, 2]
    coefficients = torch.zeros(3, 2, 2, dtype=torch.float64)
    seen = torch.tensor([[True, True, False], [True, True, True]])
    left, agreement = person_left(coefficients, table, sight, seen, 1)
    torch.testing.assert_close(left[0], left_world)  # view 2 (flipped) does not see the limb: not counted
    torch.testing.assert_close(agreement, torch.tensor([1.0, 1.0 / 3.0], dtype=torch.float64))
    _, mixed = person_left(coefficients, table, sight, seen, 2)  # the mean of both crops: no direction at all
    torch.testing.assert_close(mixed, torch.zeros(2, dtype=torch.float64))
    coefficients[0, 0, 0] = float("nan")  # view 0's crop not finite in frame 0: only view 1 left
    torch.testing.assert_close(person_left(coefficients, table, sight, seen, 1)[1][0], torch.tensor(0.0).double())
    with pytest.raises(ValueError, match="seen"):
        person_left(coefficients, table, sight, seen[:, :2], 1)


def _turn(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_view_proposals_turn_each_views_match_along_its_sight_and_fuse_the_views():
    # One limb, two training crops (rotations 0 and 90 degrees about the sight ray); two cameras. View 0's crop
    # matches crop 1 exactly, view 1's lies 0.5 from crop 0; a NaN crop is no estimate.
    rot = torch.stack([_turn(0), _turn(90)])
    table = PoseTable(torch.tensor([[0.0, 0.0], [4.0, 0.0]], dtype=torch.float64), rot[..., 2], rot,
                      torch.zeros(2, 3, dtype=torch.float64), torch.tensor([7, 9]))
    bank = PoseBank.stack([table])
    eye = torch.tensor([[0.0, -4.0, 1.0], [4.0, 0.0, 1.0]], dtype=torch.float64)
    R, _ = look_at(eye, torch.zeros(2, 3, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    points = torch.tensor([[[[0.1, 0.2, 0.9], [0.0, 0.0, 1.0]]]], dtype=torch.float64)  # (B=1, L=1, K=2, 3)
    coefficients = torch.tensor([[[[[4.0, 0.0], [4.0, 0.0]]]], [[[[0.0, 0.5], [math.nan, 0.0]]]]],
                                dtype=torch.float64)  # (V=2, B, L, K, J)
    world, found, distance, frame = view_rotations(coefficients, bank, eye, R, points)
    sight = ray_frames(eye, R, points)  # (B, L, K, V, 3, 3)
    torch.testing.assert_close(world[0, 0, 0], sight[0, 0, :, 0] @ rot[1])
    torch.testing.assert_close(world[1, 0, 0, 0], sight[0, 0, 0, 1] @ rot[0])
    assert found[:, 0, 0].tolist() == [[True, True], [True, False]]
    torch.testing.assert_close(distance[:, 0, 0], torch.tensor([[0.0, 0.0], [0.5, math.inf]], dtype=torch.float64))
    assert frame[:, 0, 0].tolist() == [[9, 9], [7, -1]]
    scores = torch.tensor([[[1.0, -math.inf]]], dtype=torch.float64)
    props = view_proposals(("head",), points, scores, coefficients, bank, eye, R)
    torch.testing.assert_close(props.rotation[0, 0, 0], fuse_rotations(world[:, 0, 0, 0].unsqueeze(0),
                                                                       torch.ones(1, 2, dtype=torch.float64))[0])
    torch.testing.assert_close(props.rotation[0, 0, 1], world[0, 0, 0, 1])  # the one view with an estimate
    torch.testing.assert_close(props.axis, props.rotation[..., 2])
    assert props.valid.tolist() == [[[True, False]]] and props.train_index.tolist() == [[[9, -1]]]
    assert torch.equal(props.position, points)


def test_composite_proposals_move_by_the_examples_offset_and_keep_its_pose():
    table = _table(m=6, j=3, seed=4)
    table = PoseTable(table.coefficients, table.axis, table.rotation, torch.randn(6, 3, dtype=torch.float64),
                      table.frame)
    bank = PoseBank.stack([table, table])
    points = torch.randn(1, 2, 3, 3, dtype=torch.float64)
    m = torch.tensor([[[1, 4, 2], [5, 0, 0]]])
    coefficients = table.coefficients[m]  # (B=1, L=2, K=3, J): each query an example exactly
    scores = torch.tensor([[[0.5, 1.0, -math.inf], [2.0, 0.0, 1.0]]], dtype=torch.float64)
    props = composite_proposals(("a", "b"), points, scores, coefficients, bank)
    torch.testing.assert_close(props.position, points + table.offset[m])
    torch.testing.assert_close(props.axis, table.axis[m])
    assert props.train_index.tolist() == [[[2, 8, -1], [10, 0, 0]]] and not props.valid[0, 0, 2]
    coefficients[0, 1, 0, 0] = math.nan  # a crop that is not finite: no pose, not a proposal
    props = composite_proposals(("a", "b"), points, scores, coefficients, bank)
    assert not props.valid[0, 1, 0] and props.train_index[0, 1, 0] == -1 and props.valid[0, 1, 1:].all()
