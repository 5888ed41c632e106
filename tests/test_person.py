"""Tests for limbtorch.person: locating the person from silhouettes (the coarse hull's largest blob)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import limbtorch as lt
from limbtorch.body import JOINT_NAMES
from limbtorch.person import INNER_MARGIN_M, PersonLocation, PersonSearch, fit_person_search, locate_person
from tests.conftest import assert_close
from tests.test_carving import make_rig, sphere_masks

_ROOM = torch.tensor([[-3.5, -3.5, 0.0], [3.5, 3.5, 2.3]], dtype=torch.float64)  # the built-in circle walk's area


def test_locate_person_on_the_built_in_capture():
    cap = lt.synthetic.make_capture(frames=40, views=4, size=(120, 160), seed=0, background_frames=0)
    index = [0, 13, 26, 39]  # different places on the circle
    where = locate_person(cap.true_masks(index), cap.rig, _ROOM.to(cap.rig.dtype), voxel_m=0.05)
    joints = cap.joints[index]
    pelvis = joints[:, JOINT_NAMES.index("pelvis")].to(where.centre)
    head = joints[:, JOINT_NAMES.index("head_top"), 2].to(where.centre)
    assert where.found.all()
    assert ((where.centre[:, :2] - pelvis[:, :2]).norm(dim=-1) < 0.15).all(), (where.centre, pelvis)
    assert ((where.high - head).abs() < 0.15).all() and (where.low.abs() < 0.15).all()
    assert ((where.height_m - head).abs() < 0.25).all()


def test_locate_person_with_a_voxel_table_is_the_same():
    # The detector locates the person through a voxel table of the search volume: the same location exactly.
    cap = lt.synthetic.make_capture(frames=40, views=4, size=(120, 160), seed=1, background_frames=0)
    masks = cap.true_masks([0, 9, 21, 33])
    masks[1, 2, 40:] = False  # a view that misses the legs: found only with 3 of 4 views
    masks[2] = False  # nobody
    volume = _ROOM.to(cap.rig.dtype)
    for need in (None, 3):
        table = PersonSearch(torch.zeros(1, 2, 3), volume, 2).table(cap.rig, 0.05, need)
        where = locate_person(masks, cap.rig, volume, voxel_m=0.05, min_views=need, table=table)
        want = locate_person(masks, cap.rig, volume, voxel_m=0.05, min_views=need)
        for field in ("centre", "low", "high", "volume_m3", "found"):
            assert torch.equal(getattr(where, field), getattr(want, field)), (need, field)
        assert where.found[[0, 3]].all() and not where.found[2]
    with pytest.raises(ValueError, match="table"):
        locate_person(masks, cap.rig, volume, voxel_m=0.1, table=table)  # another voxel size
    with pytest.raises(ValueError, match="table"):
        locate_person(masks, cap.rig, volume + 0.5, voxel_m=0.05, table=table)
    with pytest.raises(TypeError, match="table"):
        locate_person(masks, cap.rig, volume, voxel_m=0.05, table=lt.carving.ray_table(cap.rig))
    with pytest.raises(TypeError, match="rig"):
        locate_person(masks, "rig", volume, voxel_m=0.05, table=table)
    one = table.hull(masks[0], 3)  # one frame's (V, H, W) masks, as visual_hull takes them
    assert torch.equal(one.occupied, table.hull(masks[:1], 3).occupied)


def test_locate_person_keeps_the_largest_blob_and_finds_nobody_in_empty_frames():
    rig = make_rig(4, (60, 80))
    big = sphere_masks(rig, torch.tensor([[0.5, 0.0, 1.0]], dtype=torch.float64), torch.tensor([0.35]))
    small = sphere_masks(rig, torch.tensor([[-0.6, 0.3, 1.0]], dtype=torch.float64), torch.tensor([0.15]))
    masks = torch.cat([big | small, torch.zeros_like(big)])  # (2, V, H, W): two blobs; nothing
    box = torch.tensor([[-1.2, -1.2, 0.2], [1.2, 1.2, 1.8]], dtype=torch.float64)
    where = locate_person(masks, rig, box, voxel_m=0.05, radius_m=0.5)
    assert where.found.tolist() == [True, False]
    assert (where.centre[0] - torch.tensor([0.5, 0.0, 1.0], dtype=torch.float64)).norm() < 0.05
    assert abs(float(where.height_m[0]) - 0.7) < 0.15 and float(where.height_m[1]) == 0
    assert torch.equal(where.centre[1], torch.zeros(3, dtype=torch.float64))


def test_locate_person_errors():
    rig = make_rig(4, (60, 80))
    masks = torch.zeros(1, 4, 60, 80, dtype=torch.bool)
    box = torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="up_axis"):
        locate_person(masks, rig, box, up_axis=3)
    with pytest.raises(ValueError, match="volume"):
        locate_person(masks, rig, box[0])
    with pytest.raises(ValueError, match="voxel_m"):
        locate_person(masks, rig, box, voxel_m=0.0)
    with pytest.raises(ValueError, match="min_views"):
        locate_person(masks, rig, box, min_views=5)


def test_fit_person_search_regions_hold_the_offsets_at_any_heading():
    g = torch.Generator().manual_seed(0)
    t, n_limbs = 30, 3
    where = PersonLocation(torch.rand(t, 3, generator=g, dtype=torch.float64) * 4, torch.zeros(t, dtype=torch.float64),
                           torch.full((t,), 1.8, dtype=torch.float64), torch.ones(t, dtype=torch.float64),
                           torch.ones(t, dtype=torch.bool))
    offsets = torch.randn(t, n_limbs, 3, generator=g, dtype=torch.float64) * 0.3
    centres = where.centre[:, None] + offsets
    centres[4, 1] = math.nan  # a missing limb is left out
    volume = torch.tensor([[-1.0, -1.0, -0.5], [5.0, 5.0, 3.0]], dtype=torch.float64)
    search = fit_person_search(centres, where, volume, up_axis=2, margin_m=0.1)
    seen = torch.isfinite(centres).all(-1)
    reach = torch.where(seen, offsets[..., :2].norm(dim=-1), 0.0).amax(0) + 0.1
    up = offsets[..., 2].masked_fill(~seen, math.nan)
    assert_close(search.regions[:, 1, :2], reach[:, None].expand(-1, 2), atol=1e-12, rtol=0)
    assert_close(search.regions[:, 0, :2], -reach[:, None].expand(-1, 2), atol=1e-12, rtol=0)
    assert_close(search.regions[:, 0, 2], torch.from_numpy(np.nanmin(up.numpy(), 0)) - 0.1, atol=1e-12, rtol=0)
    assert_close(search.regions[:, 1, 2], torch.from_numpy(np.nanmax(up.numpy(), 0)) + 0.1, atol=1e-12, rtol=0)
    # Any heading: the training offsets turned about the up axis stay inside each frame's boxes.
    angle = torch.tensor(2.0, dtype=torch.float64)
    turn = torch.tensor([[angle.cos(), -angle.sin(), 0], [angle.sin(), angle.cos(), 0], [0, 0, 1]])
    elsewhere = PersonLocation(where.centre + torch.tensor([0.7, -0.4, 0.0], dtype=torch.float64), where.low,
                               where.high, where.volume_m3, where.found.clone())
    elsewhere.found[3] = False
    boxes = search.boxes(elsewhere)  # (T, L, 2, 3)
    moved = elsewhere.centre[:, None] + offsets @ turn.T
    inside = ((moved >= boxes[:, :, 0]) & (moved <= boxes[:, :, 1])).all(-1)
    assert inside[seen & elsewhere.found[:, None]].all()
    assert torch.equal(boxes[3], volume[0].expand(n_limbs, 2, 3))  # nobody found: an empty box
    assert search.to(dtype=torch.float32).regions.dtype == torch.float32
    # Each limb's clearance from the centre's vertical axis: the nearest its centre came, less INNER_MARGIN_M.
    radial = offsets[..., :2].norm(dim=-1).masked_fill(~seen, math.inf)
    want = [max(0.0, min(radial[:, i].tolist()) - INNER_MARGIN_M) for i in range(n_limbs)]
    assert search.inner.tolist() == pytest.approx(want, abs=1e-12)
    assert search.to(dtype=torch.float32).inner.dtype == torch.float32


def test_person_search_off_axis_keeps_the_learned_clearance():
    # A limb's points nearer the vertical axis through the person's centre than its clearance are not clear of
    # it (distance across the floor only: height does not count); a frame where nobody was found keeps them all.
    regions = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]).expand(2, 2, 3)
    volume = torch.tensor([[-3.0, -3.0, 0.0], [3.0, 3.0, 2.0]])
    search = PersonSearch(regions, volume, 2, torch.tensor([0.0, 0.2]))
    where = PersonLocation(torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]]), torch.zeros(2), torch.full((2,), 1.8),
                           torch.full((2,), 0.15), torch.tensor([True, False]))
    offsets = torch.tensor([[0.1, 0.0, 0.9], [0.0, -0.25, -0.5], [0.15, 0.15, 0.0]])  # radial 0.1, 0.25, 0.21
    points = (where.centre[:, None, None] + offsets).expand(2, 2, 3, 3)  # (B, L, N, 3)
    clear = search.off_axis(points, where)
    assert clear[0, 0].all()  # no clearance
    assert clear[0, 1].tolist() == [False, True, True]
    assert clear[1].all()  # nobody found
    assert PersonSearch(regions, volume, 2).off_axis(points, where).all()  # none learned (an older model file)
    # up along x: the same points turned so, with a large offset along the up axis, rule the same
    turned = PersonSearch(regions, volume, 0, torch.tensor([0.0, 0.2]))
    up_x = PersonLocation(where.centre.roll(1, -1), where.low, where.high, where.volume_m3, where.found)
    assert torch.equal(turned.off_axis(points.roll(1, -1), up_x), clear)
    with pytest.raises(ValueError, match="points"):
        search.off_axis(points[:1], where)
    with pytest.raises(ValueError, match="inner"):
        PersonSearch(regions, volume, 2, torch.tensor([0.1, -0.1]))
    with pytest.raises(ValueError, match="inner"):
        PersonSearch(regions, volume, 2, torch.zeros(3))


def test_fit_person_search_and_person_search_errors():
    where = PersonLocation(torch.zeros(2, 3), torch.zeros(2), torch.zeros(2), torch.zeros(2),
                           torch.zeros(2, dtype=torch.bool))
    centres = torch.zeros(2, 1, 3)
    volume = torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]])
    with pytest.raises(ValueError, match="no person"):
        fit_person_search(centres, where, volume, 2, 0.1)
    found = PersonLocation(*(f for f in (where.centre, where.low, where.high, where.volume_m3)),
                           torch.ones(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="limbs \\[0\\]"):
        fit_person_search(torch.full((2, 1, 3), math.nan), found, volume, 2, 0.1)
    with pytest.raises(ValueError, match="where"):
        fit_person_search(torch.zeros(3, 1, 3), found, volume, 2, 0.1)
    with pytest.raises(ValueError, match="margin_m"):
        fit_person_search(centres, found, volume, 2, -0.1)
    with pytest.raises(ValueError, match="up_axis"):
        PersonSearch(torch.zeros(1, 2, 3), volume, 3)
    with pytest.raises(ValueError, match="regions"):
        PersonSearch(torch.ones(1, 2, 3) * torch.tensor([[1.0], [-1.0]]), volume, 2)  # min > max
