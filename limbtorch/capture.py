"""``Capture``: a camera rig with synchronised frames, optional background frames and optional 3D joints."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from limbtorch._check import check_shape, check_tensor
from limbtorch.cameras import CameraRig

__all__ = ["Capture", "FrameSource", "TensorFrames", "FrameIndex"]

FrameIndex = int | slice | Sequence[int] | range


@runtime_checkable
class FrameSource(Protocol):
    """Where a capture's frames come from (videos, image folders, memory, a renderer).

    ``read`` returns (B, V, 3, H, W) uint8 RGB, each view padded at the bottom/right to the rig's
    ``max_image_size`` with zeros.
    """

    def __len__(self) -> int: ...

    def read(self, indices: Sequence[int]) -> Tensor: ...


class TensorFrames:
    """Frames held in memory: a (T, V, 3, H, W) uint8 tensor."""

    def __init__(self, frames: Tensor, name: str = "frames") -> None:
        check_shape(frames, "T V 3 H W", name)
        if frames.dtype != torch.uint8:
            raise TypeError(f"{name}: expected dtype torch.uint8, got {frames.dtype}")
        self.data = frames

    def __len__(self) -> int:
        return self.data.shape[0]

    def read(self, indices: Sequence[int]) -> Tensor:
        """(B, V, 3, H, W) uint8 of the given frame indices."""
        return self.data[torch.as_tensor(list(indices), dtype=torch.int64, device=self.data.device)]


class Capture:
    """A calibrated multi-view capture: rig + frames (lazy) + optional background frames + optional joints.

    Args:
        rig: the V cameras.
        frames: source of the T synchronised frames.
        background: source of frames of the empty scene, or None.
        joints: (T, J, 3) float joint positions, world frame, metres (NaN = missing), or None.
        joint_names: J names (``limbtorch.body`` naming) when ``joints`` is given.
        fps: frame rate in Hz, or None when unknown.
    """

    def __init__(self, rig: CameraRig, frames: FrameSource, *, background: FrameSource | None = None,
                 joints: Tensor | None = None, joint_names: Sequence[str] | None = None,
                 fps: float | None = None) -> None:
        if not isinstance(rig, CameraRig):
            raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
        if not isinstance(frames, FrameSource):
            raise TypeError(f"frames: expected a FrameSource (len + read), got {type(frames).__name__}")
        if len(frames) < 1:
            raise ValueError("frames: expected at least one frame, got an empty source")
        if background is not None and not isinstance(background, FrameSource):
            raise TypeError(f"background: expected a FrameSource or None, got {type(background).__name__}")
        if joints is not None:
            check_tensor(joints, "joints")
            check_shape(joints, f"{len(frames)} J 3", "joints")
            if not joints.is_floating_point():
                raise TypeError(f"joints: expected a floating-point tensor, got {joints.dtype}")
            if joint_names is None or len(joint_names) != joints.shape[1]:
                raise ValueError(f"joint_names: expected {joints.shape[1]} names for joints, got {joint_names}")
        self.rig = rig
        self._frames = frames
        self._background = background
        self.joints = joints
        self.joint_names: tuple[str, ...] | None = tuple(joint_names) if joint_names is not None else None
        self.fps = fps

    @classmethod
    def from_tensors(cls, rig: CameraRig, frames: Tensor, *, background: Tensor | None = None,
                     joints: Tensor | None = None, joint_names: Sequence[str] | None = None,
                     fps: float | None = None) -> Capture:
        """A capture held in memory: frames (T, V, 3, H, W) uint8, background (T', V, 3, H, W) uint8."""
        bg = TensorFrames(background, "background") if background is not None else None
        return cls(rig, TensorFrames(frames, "frames"), background=bg, joints=joints, joint_names=joint_names,
                   fps=fps)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def has_background(self) -> bool:
        """Whether background-only frames are available."""
        return self._background is not None and len(self._background) > 0

    def _indices(self, index: FrameIndex, length: int, name: str) -> list[int]:
        if isinstance(index, bool):
            raise TypeError(f"{name}: expected an int, slice or sequence of ints, got bool")
        if isinstance(index, int):
            if not -length <= index < length:
                raise IndexError(f"{name}: frame {index} out of range for {length} frames")
            return [index % length]
        if isinstance(index, slice):
            return list(range(length))[index]
        if isinstance(index, Tensor):
            index = index.flatten().tolist()
        try:
            out = [int(i) for i in index]
        except TypeError as err:
            raise TypeError(f"{name}: expected an int, slice or sequence of ints, got {type(index).__name__}") from err
        bad = [i for i in out if not -length <= i < length]
        if bad:
            raise IndexError(f"{name}: frames {bad[:5]} out of range for {length} frames")
        return [i % length for i in out]

    def frames(self, index: FrameIndex) -> Tensor:
        """(B, V, 3, H, W) uint8 RGB frames, read lazily; an int index gives B = 1."""
        return self._frames.read(self._indices(index, len(self), "index"))

    def background(self, max_frames: int | None = None) -> Tensor:
        """(T', V, 3, H, W) uint8 background-only frames, evenly spread, at most ``max_frames`` of them."""
        if not self.has_background:
            raise ValueError("background: this capture has no background frames")
        total = len(self._background)  # type: ignore[arg-type]
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames: expected a positive int or None, got {max_frames}")
        n = total if max_frames is None else min(total, max_frames)
        idx = torch.linspace(0, total - 1, n).round().long().unique().tolist()
        return self._background.read(idx)  # type: ignore[union-attr]

    def valid_pixels(self) -> Tensor:
        """(V, H, W) bool: which pixels of the padded frame belong to each camera's own image."""
        h, w = self.rig.max_image_size
        rows = torch.arange(h)[None, :, None] < self.rig.image_size[:, 0, None, None].cpu()
        cols = torch.arange(w)[None, None, :] < self.rig.image_size[:, 1, None, None].cpu()
        return rows & cols

    def __repr__(self) -> str:
        joints = "none" if self.joints is None else f"{tuple(self.joints.shape)}"
        return (f"Capture(frames={len(self)}, views={self.rig.num_views}, sizes={self.rig.sizes}, "
                f"background={len(self._background) if self._background is not None else 0}, joints={joints})")
