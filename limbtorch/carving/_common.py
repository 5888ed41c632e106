"""What the carving modules share: argument checks, the masks' own pixels, padding, step counts."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch._check import as_generator, check_same_device, check_shape, check_tensor
from limbtorch._random import random_bits, uniform
from limbtorch.cameras import CameraRig

_LENGTH = "a positive length in metres"  # what step_m and voxel_m must be
_STREAM = 1 << 48  # counter offset between a sampler's kinds of draws (pixel draws, subset keys)


class _Draws:
    """Where a sampler's randomness comes from: one ``torch.Generator`` for the whole batch, or per-frame keys
    (B,) int64 whose counter-based streams (``limbtorch._random``) make each frame's draws its own."""

    def __init__(self, source: object, frames: int) -> None:
        self.keys: Tensor | None = None
        self.generator: torch.Generator | None = None
        if isinstance(source, Tensor):
            check_shape(source, f"{frames}", "generator")
            if source.dtype != torch.int64:
                raise TypeError(f"generator: expected per-frame keys of dtype torch.int64, got {source.dtype}")
            self.keys = source
        else:
            self.generator = as_generator(source)

    def uniform(self, shape: tuple[int, ...], frame_dim: int, device: torch.device, stream: int = 0) -> Tensor:
        """float64 uniforms in [0, 1) of ``shape`` (its ``frame_dim`` axis runs over the B frames) on ``device``;
        from the generator, in ``torch.rand``'s order (float32 values), or per frame from its key."""
        if self.generator is not None:
            return torch.rand(shape, generator=self.generator, device=self.generator.device).to(device,
                                                                                                   torch.float64)
        rest = shape[:frame_dim] + (1,) + shape[frame_dim + 1:]
        counters = torch.arange(math.prod(rest), device=device, dtype=torch.int64).reshape(rest) + stream * _STREAM
        keys = self.keys.to(device).reshape([-1 if d == frame_dim else 1 for d in range(len(shape))])
        return uniform(keys, counters)

    def bits(self, frame: Tensor, identity: Tensor, count_bits: int, stream: int = 0) -> Tensor:
        """(M,) int64 random values in [0, 2^count_bits) for M items of frames ``frame`` (M,), each named within
        its frame by ``identity`` (M,) int64 (a counter that does not depend on the batch)."""
        if self.generator is not None:
            return torch.randint(0, 1 << count_bits, frame.shape, generator=self.generator,
                                 device=self.generator.device).to(frame.device)
        keys = self.keys.to(frame.device).index_select(0, frame)
        return random_bits(keys, identity + stream * _STREAM) & ((1 << count_bits) - 1)

    def uniform_at(self, counters: Tensor, shape: tuple[int, ...], device: torch.device) -> Tensor:
        """(B, *counters.shape) float64 uniforms (``shape``) of the items named by int64 ``counters`` in every frame
        (names that do not depend on the batch); from the generator, ``torch.rand`` of ``shape``."""
        if self.generator is not None:
            return torch.rand(shape, generator=self.generator, device=self.generator.device).to(device,
                                                                                                   torch.float64)
        keys = self.keys.to(device).reshape(-1, *([1] * counters.dim()))  # type: ignore[union-attr]
        return uniform(keys, counters.to(device)[None])


# ---------------------------------------------------------------------- validation
def _own_pixels(masks: Tensor, rig: CameraRig) -> Tensor:
    """Masks with the padding of smaller cameras cleared (unchanged when every camera has the largest size)."""
    if all(size == rig.max_image_size for size in rig.sizes):
        return masks
    return masks & rig.own_pixels()


def _padded(masks: Tensor) -> Tensor:
    """(B, V, H+2, W+2) masks with a ring of background, so clamped pixel indices need no bounds test."""
    return torch.nn.functional.pad(masks, (1, 1, 1, 1))


def _steps_to_cover(diagonal_m: float, step_m: float) -> int:
    """Steps from the midpoint outwards that cover every segment of boxes whose longest diagonal is
    ``diagonal_m`` (``_check_boxes``): 1 + 2 floor(d / 2 step) (1 for no boxes, d = 0)."""
    return 1 + 2 * int(math.floor(diagonal_m / (2 * step_m) + 1e-9))


def _check_masks(masks: Tensor, rig: CameraRig) -> dict[str, int]:
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    check_tensor(masks, "masks")
    h, w = rig.max_image_size
    dims = check_shape(masks, f"B {rig.num_views} {h} {w}", "masks")
    if masks.dtype != torch.bool:
        raise TypeError(f"masks: expected dtype torch.bool, got {masks.dtype}")
    check_same_device(masks, rig.K, "masks", "the rig")
    return dims


def _check_boxes(boxes: Tensor, name: str = "boxes") -> tuple[float, list[float]]:
    """Validate (..., 2, 3) floating-point boxes [min_xyz, max_xyz] (finite, min <= max); returns their longest
    diagonal and their largest extent along x, y and z, metres (0 for no boxes), read back with the check: one
    read-back when the boxes are fine."""
    if not boxes.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got dtype {boxes.dtype}")
    if boxes.numel() == 0:
        return 0.0, [0.0, 0.0, 0.0]
    finite = torch.isfinite(boxes).all()
    inverted = (boxes[..., 0, :] > boxes[..., 1, :]).any(-1)
    extent = (boxes[..., 1, :] - boxes[..., 0, :]).reshape(-1, 3)  # (n, 3)
    fine = (finite & ~inverted.any()).to(extent.dtype)
    ok, diagonal, *largest = torch.cat([fine[None], extent.norm(dim=-1).amax()[None], extent.amax(0)]).tolist()
    if ok:
        return diagonal, largest
    if not finite:
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    if inverted.any():
        first = boxes[tuple(inverted.nonzero()[0])].tolist()
        raise ValueError(f"{name}: expected [min_xyz, max_xyz] with min <= max, got {int(inverted.sum())} inverted "
                         f"box(es), the first {first}")


def _min_views(min_views: object, rig: CameraRig) -> int:
    """``min_views`` as an int in [1, V] (None: V, every view, the paper); ValueError/TypeError otherwise."""
    if min_views is None:
        return rig.num_views
    if isinstance(min_views, bool) or not isinstance(min_views, int):
        raise TypeError(f"min_views: expected an int or None, got {type(min_views).__name__} {min_views!r}")
    if not 1 <= min_views <= rig.num_views:
        raise ValueError(f"min_views: expected 1 to V = {rig.num_views} views, got {min_views}")
    return min_views
