"""Tests for limbtorch.person: locating the person from silhouettes (the coarse hull's largest blob)."""

from __future__ import annotations

import pytest
import torch

import limbtorch as lt
from limbtorch.body import JOINT_NAMES
from limbtorch.person import locate_person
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
