"""The loose-limbed body model: parts in a tree, soft joints between neighbours, learned from mocap joints."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_count, check_floating, check_non_negative, check_shape, check_tensor
from limbtorch.body import JOINT_NAMES, LIMB_NAMES, joint_index, limb, limb_poses
from limbtorch.training import fit_limb_boxes

__all__ = ["BodyModel", "fit_body_model"]


@dataclass(frozen=True)
class BodyModel:
    """A tree of P parts with soft joints, learned from 3D joints (``fit_body_model``).

    parts: P part names (``limbtorch.body.LIMB_NAMES``); parent: P parent indices, -1 for the root.
    length: (P,) proximal-distal distance, metres. box: (P, 2, 3) where each part's centre can be.
    anchor_parent: (P, 3) the joint tying part p to its parent, in the parent's frame (zeros for the root).
    anchor_child: (P, 3) the same joint in part p's own frame. joint_sigma_m: (P,) its tolerance (root: 1).
    relative: (P, M, 3, 3) M training rotations of each part in its parent's frame, ``R_parent^T R_part`` (the
        joint-angle prior that message draws sample from; identity for the root).
    """

    parts: tuple[str, ...]
    parent: tuple[int, ...]
    length: Tensor
    box: Tensor
    anchor_parent: Tensor
    anchor_child: Tensor
    joint_sigma_m: Tensor
    relative: Tensor

    @property
    def num_parts(self) -> int:
        """P."""
        return len(self.parts)

    @property
    def depth(self) -> tuple[int, ...]:
        """Depth of each part in the tree (root 0)."""
        def up(p: int) -> int:
            return 0 if self.parent[p] < 0 else 1 + up(self.parent[p])
        return tuple(up(p) for p in range(self.num_parts))

    def endpoints(self, centre: Tensor, rotation: Tensor) -> Tensor:
        """(*, P, S, 2, 3) proximal and distal joints of states centre (*, P, S, 3), rotation (*, P, S, 3, 3)."""
        half = self.length[:, None, None] * centre.new_tensor([-0.5, 0.5])[:, None]  # (P, 2, 1)
        return centre[..., None, :] + half[:, None] * rotation[..., None, :, 2]  # (*, P, S, 2, 3)

    def keypoints(self, centre: Tensor, rotation: Tensor) -> tuple[Tensor, Tensor]:
        """Points that pin a part's pose: its endpoints, then the joints of its children (the torso's shoulders
        and hips), padded: (*, P, S, K, 3), and (P, K) bool, True where a keypoint is real."""
        kids = [[c for c in range(self.num_parts) if self.parent[c] == p] for p in range(self.num_parts)]
        width = max(len(k) for k in kids)
        pad = [k + [0] * (width - len(k)) for k in kids]
        local = self.anchor_parent[torch.tensor(pad, device=centre.device)].to(centre)  # (P, C, 3)
        pts = centre[..., None, :] + torch.einsum("...psij,pcj->...psci", rotation, local)  # (*, P, S, C, 3)
        mask = torch.tensor([[True, True] + [i < len(k) for i in range(width)] for k in kids], device=centre.device)
        return torch.cat([self.endpoints(centre, rotation), pts], -2), mask

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> BodyModel:
        """A copy on ``device`` / in ``dtype``."""
        f = {k: getattr(self, k).to(device=device, dtype=dtype) for k in
             ("length", "box", "anchor_parent", "anchor_child", "joint_sigma_m", "relative")}
        return BodyModel(self.parts, self.parent, **f)


def fit_body_model(joints: Tensor, parts: Sequence[str] = LIMB_NAMES, *, root: str = "torso",
                   joint_names: Sequence[str] = JOINT_NAMES, joint_sigma_m: float = 0.04,
                   box_margin_m: float = 0.15, max_relative: int = 256) -> BodyModel:
    """Learn part lengths, boxes and joint anchors (medians over frames) from training joints.

    A part's parent is the part whose distal joint is its proximal joint (elbow -> upper arm, knee -> thigh,
    neck -> torso), else the root (shoulders, hips).

    Args:
        joints: (T, J, 3) training joints, metres (NaN = missing).
        parts: P part names, including ``root``.
        root: the root part.
        joint_names: J joint names of ``joints``' columns.
        joint_sigma_m: tolerance of every joint, added in quadrature to the spread seen in training.
        box_margin_m: growth of each part's box (span of its training centres).
        max_relative: M, training frames (evenly spread) kept for the joint-angle prior.
    """
    check_tensor(joints, "joints")
    check_shape(joints, f"T {len(tuple(joint_names))} 3", "joints")
    check_floating(joints, "joints")
    if joints.shape[0] == 0:
        raise ValueError("joints: expected at least one training frame, got T = 0")
    check_non_negative(joint_sigma_m, "joint_sigma_m", "a non-negative finite distance")
    check_non_negative(box_margin_m, "box_margin_m", "a non-negative finite distance")
    check_count(max_relative, "max_relative")
    parts = tuple(parts)
    if root not in parts:
        raise ValueError(f"root: expected one of parts {parts}, got {root!r}")
    poses = limb_poses(joints, parts, joint_names=joint_names)  # (T, P, ...)
    defs = [limb(n) for n in parts]
    distal = {d.distal: i for i, d in enumerate(defs)}
    parent = [-1 if n == root else distal.get(defs[i].proximal, parts.index(root)) for i, n in enumerate(parts)]
    n_parts = len(parts)
    a_par, a_child, sigma = joints.new_zeros(n_parts, 3), joints.new_zeros(n_parts, 3), joints.new_ones(n_parts)
    for p, q in enumerate(parent):  # a small fixed list of parts
        if q < 0:
            continue
        joint = joints[:, joint_index(defs[p].proximal, joint_names)]  # (T, 3)
        in_parent = torch.einsum("tji,tj->ti", poses.rotation[:, q], joint - poses.centre[:, q])  # (T, 3)
        in_child = torch.einsum("tji,tj->ti", poses.rotation[:, p], joint - poses.centre[:, p])
        a_par[p], a_child[p] = in_parent.nanmedian(0).values, in_child.nanmedian(0).values
        spread = ((in_parent - a_par[p]).square().sum(-1).nanmean() + (in_child - a_child[p]).square().sum(-1)
                  .nanmean()) / 3
        sigma[p] = (joint_sigma_m**2 + spread).sqrt()
    parents = torch.tensor(parent, device=joints.device)  # (P,)
    complete = poses.rotation.flatten(1).isfinite().all(-1).nonzero()[:, 0]  # frames with every part
    if complete.numel() == 0:
        raise ValueError("joints: no frame has every joint the parts need")
    keep = complete[torch.linspace(0, complete.numel() - 1, min(max_relative, complete.numel())).round().long()]
    rot = poses.rotation[keep]  # (M, P, 3, 3)
    relative = (rot[:, parents.clamp_min(0)].transpose(-1, -2) @ rot).transpose(0, 1)  # (P, M, 3, 3)
    relative = torch.where((parents < 0)[:, None, None, None], torch.eye(3).to(relative), relative)
    return BodyModel(parts, tuple(parent), poses.length.nanmedian(0).values,
                     fit_limb_boxes(poses.centre, box_margin_m), a_par, a_child, sigma, relative.contiguous())
