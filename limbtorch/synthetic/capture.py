"""``make_capture``: the built-in synthetic capture, rendered lazily with exact ground truth.

Frames are rendered on read, a few at a time, and are a pure function of (arguments, frame index): the same
arguments give the same bytes whichever frames are read together. Sensor noise comes from one Gaussian bank per
camera, read at an offset that advances with the frame index, so no per-frame random draws are needed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from limbtorch import body
from limbtorch._check import check_count, check_non_negative, check_positive
from limbtorch.cameras import CameraRig
from limbtorch.capture import Capture, frame_indices
from limbtorch.synthetic.motion import Motion, walk_circle
from limbtorch.synthetic.render import pixel_rays, trace
from limbtorch.synthetic.scene import lighting, make_rig, render_scene
from limbtorch.synthetic.subject import PART_LIMBS, PART_NAMES, Subject, body_parts, sample_subject
from limbtorch.synthetic.texture import albedo

__all__ = ["SyntheticCapture", "SyntheticFrames", "make_capture"]

_NOISE_STEP = 7919  # bank offset between consecutive frames (a prime, so frames see shifted, unrelated samples)
_MAX_RING_M = 5.6  # cameras stay inside the 12 m x 12 m room
_CHUNK_FRAMES = 8  # frames traced at once: bounds the (pixel, part) pair buffers to ~100 MB at 640x480


class _Renderer:
    """Shared state of one synthetic capture: rays, the lit room, camera gains, the noise bank."""

    def __init__(self, rig: CameraRig, subject: Subject, motion: Motion, *, total_frames: int, noise_sigma: float,
                 illumination_drift: float, seed: int) -> None:
        self.rig = rig.to(dtype=torch.float32)
        self.subject, self.motion = subject, motion
        self.rays = pixel_rays(self.rig)  # (V, H*W, 3)
        v = rig.num_views
        k = torch.arange(v, dtype=torch.float32, device=rig.device)
        gain = 1 + 0.06 * torch.sin(2.3 * k + 0.5)  # (V,) per-camera exposure
        balance = 1 + 0.03 * torch.stack([torch.sin(1.7 * k), torch.sin(2.9 * k + 1), torch.sin(4.1 * k + 2)], -1)
        self.gain = gain[:, None] * balance  # (V, 3)
        scene = render_scene(self.rig, self.rays)  # (V, 3, H, W)
        self.scene = scene * self.gain[..., None, None]
        self.background = (self.scene * 255).round().clamp(0, 255).to(torch.int16)  # (V, 3, H, W)
        self.drift = float(illumination_drift)
        h, w = self.rig.max_image_size
        self.bank_len = 3 * h * w + _NOISE_STEP * total_frames
        gen = torch.Generator().manual_seed(int(seed) * 104729 + 11)
        bank = torch.randn(v, self.bank_len, generator=gen) * float(noise_sigma)
        self.bank = bank.round().clamp(-127, 127).to(device=rig.device, dtype=torch.int16)  # (V, L)

    def _noise(self, index: Tensor) -> Tensor:
        """(B, V, 3, H, W) int16 noise of global frame indices ``index`` (B,); read only (may alias the bank)."""
        v = self.rig.num_views
        h, w = self.rig.max_image_size
        first, last = int(index.min()), int(index.max())
        window = torch.as_strided(self.bank, (last - first + 1, v, 3, h, w),
                                  (_NOISE_STEP, self.bank_len, h * w, w, 1), first * _NOISE_STEP)
        if last - first + 1 == index.numel() and bool((index[1:] > index[:-1]).all()):
            return window  # consecutive frames: a view of the bank, no copy
        return window.index_select(0, index - first)

    def _gain(self, index: Tensor) -> Tensor:
        """(B,) slow illumination drift of global frame indices (1 where off)."""
        if self.drift == 0:
            return torch.ones(index.shape, device=index.device)
        t = index.to(torch.float32) / self.motion.fps
        return 1 + self.drift * torch.sin(2 * math.pi * t / 20.0)

    def empty(self, index: Tensor) -> Tensor:
        """(B, V, 3, H, W) uint8 frames of the empty room at global frame indices ``index``."""
        noise = self._noise(index)  # (B, V, 3, H, W) int16, possibly a strided view of the bank
        out = torch.empty(noise.shape, dtype=torch.int16, device=noise.device)  # contiguous
        if self.drift == 0:
            torch.add(noise, self.background[None], out=out)
        else:
            lit = (self.scene[None] * self._gain(index)[:, None, None, None, None] * 255).round()
            torch.add(noise, lit.to(torch.int16), out=out)
        return out.clamp_(0, 255).to(torch.uint8)

    def render(self, index: Tensor, *, shade: bool = True) -> tuple[Tensor | None, Tensor]:
        """Frames (B, V, 3, H, W) uint8 (None when ``shade`` is False) and part labels (B, V, H, W) int8 (-1: none)."""
        b, v = index.numel(), self.rig.num_views
        h, w = self.rig.max_image_size
        joints = self.motion.joints[index.cpu()].to(device=self.rig.device, dtype=torch.float32)
        toes = self.motion.toes[index.cpu()].to(device=self.rig.device, dtype=torch.float32)
        parts = body_parts(joints, toes, self.subject, self.motion.scale)
        hits = trace(parts, self.rig, self.rays)
        pix = (hits.frame * v + hits.view) * (h * w) + hits.pixel  # (M,) into (B, V, H, W)
        labels = torch.full((b, v, h, w), -1, dtype=torch.int8, device=self.rig.device)
        labels.view(-1)[pix] = hits.part.to(torch.int8)
        if not shade:
            return None, labels
        color = albedo(hits.part, hits.point, parts.length[hits.frame, hits.part], self.subject, self.motion.scale)
        light = lighting(hits.normal) * self._gain(index)[hits.frame]  # (M,)
        value = (color * light[:, None] * self.gain[hits.view] * 255).round()  # (M, 3)
        chan = torch.arange(3, device=pix.device)
        flat = ((hits.frame * v + hits.view)[:, None] * 3 + chan) * (h * w) + hits.pixel[:, None]  # (M, 3)
        noise_at = index[hits.frame][:, None] * _NOISE_STEP + chan * (h * w) + hits.pixel[:, None]  # (M, 3)
        noise = self.bank.view(-1).index_select(0, (hits.view[:, None] * self.bank_len + noise_at).flatten())
        noise = noise.view(-1, 3)
        frames = self.empty(index)
        frames.view(-1)[flat] = (value + noise).clamp(0, 255).to(torch.uint8)
        return frames, labels


class SyntheticFrames:
    """A ``FrameSource`` that renders frames on read (``offset`` shifts into the noise bank: background frames).

    The part labels of the last read are kept, so ``true_masks`` right after ``frames`` costs nothing.
    """

    def __init__(self, renderer: _Renderer, length: int, *, offset: int = 0, person: bool = True) -> None:
        self._r, self._len, self._offset, self._person = renderer, int(length), int(offset), person
        self._labels: tuple[tuple[int, ...], Tensor] | None = None

    def __len__(self) -> int:
        return self._len

    def _chunks(self, key: tuple[int, ...]) -> list[Tensor]:
        device = self._r.rig.device
        return [torch.tensor(key[s:s + _CHUNK_FRAMES], dtype=torch.int64, device=device)
                for s in range(0, len(key), _CHUNK_FRAMES)]  # memory chunks

    def read(self, indices: Sequence[int]) -> Tensor:
        """(B, V, 3, H, W) uint8 frames."""
        key = tuple(int(i) for i in indices)
        if not key:
            h, w = self._r.rig.max_image_size
            return torch.zeros(0, self._r.rig.num_views, 3, h, w, dtype=torch.uint8, device=self._r.rig.device)
        if not self._person:
            return torch.cat([self._r.empty(index + self._offset) for index in self._chunks(key)])
        frames, labels = zip(*(self._r.render(index) for index in self._chunks(key)), strict=True)
        self._labels = (key, torch.cat(labels))
        return torch.cat(frames)  # type: ignore[arg-type]

    def labels(self, indices: Sequence[int]) -> Tensor:
        """(B, V, H, W) int8 part index per pixel (-1: no part); traced without shading unless just read."""
        key = tuple(int(i) for i in indices)
        if not key:
            h, w = self._r.rig.max_image_size
            return torch.zeros(0, self._r.rig.num_views, h, w, dtype=torch.int8, device=self._r.rig.device)
        if self._labels is not None and self._labels[0] == key:
            return self._labels[1].clone()
        return torch.cat([self._r.render(index, shade=False)[1] for index in self._chunks(key)])


class SyntheticCapture(Capture):
    """A ``Capture`` rendered by limbtorch, with exact ground truth.

    Beyond ``Capture``: ``subject`` (the person), ``motion`` (joints, toe tips, fps), ``toes`` (T, 2, 3),
    ``part_names``, ``true_parts(i)``, ``true_limbs(i)``, ``true_masks(i)`` and ``clean_background()``.
    """

    def __init__(self, rig: CameraRig, renderer: _Renderer, frames: int, background_frames: int) -> None:
        self._renderer = renderer
        self._source = SyntheticFrames(renderer, frames)
        bg = SyntheticFrames(renderer, background_frames, offset=frames, person=False) if background_frames else None
        motion = renderer.motion
        super().__init__(rig, self._source, background=bg, joints=motion.joints.to(rig.device),
                         joint_names=body.JOINT_NAMES, fps=motion.fps)
        self.subject: Subject = renderer.subject
        self.motion: Motion = motion
        self.toes: Tensor = motion.toes.to(rig.device)
        self.part_names: tuple[str, ...] = PART_NAMES

    def render(self, index: Tensor, *, shade: bool = True) -> tuple[Tensor | None, Tensor]:
        """Render frames afresh, past the read cache (the synthetic benchmark times this).

        Args:
            index: (B,) int64 frame indices.
            shade: False gives the geometry alone (frames None).

        Returns:
            frames (B, V, 3, H, W) uint8 (None when ``shade`` is False) and part labels (B, V, H, W) int8 (-1: none).
        """
        return self._renderer.render(index, shade=shade)

    def clean_background(self) -> Tensor:
        """(V, 3, H, W) uint8: the empty room as each camera sees it without sensor noise or drift."""
        return self._renderer.background.clamp(0, 255).to(torch.uint8)

    def true_parts(self, index: int | slice | Sequence[int]) -> Tensor:
        """(B, V, H, W) int8: index into ``part_names`` of the body part seen at each pixel, -1 where none."""
        return self._source.labels(frame_indices(index, len(self), "index"))

    def true_limbs(self, index: int | slice | Sequence[int]) -> Tensor:
        """(B, V, H, W) int8: index into ``limbtorch.body.LIMB_NAMES`` of the limb seen at each pixel, -1 where
        none (hands count with the lower arms, feet with the calves, neck and pelvis with the torso)."""
        lut = torch.tensor([body.LIMB_NAMES.index(n) if n else -1 for n in PART_LIMBS] + [-1], dtype=torch.int8)
        parts = self.true_parts(index).long()  # -1 picks the trailing -1
        return lut.to(parts.device)[parts]

    def true_masks(self, index: int | slice | Sequence[int]) -> Tensor:
        """(B, V, H, W) bool: exact foreground (the person) of each view."""
        return self.true_parts(index) >= 0


def _positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value}")
    return value


def _between_cameras(motion: Motion, rig: CameraRig) -> Motion:
    """Turn a motion about the vertical so the long axis of its path points between the two cameras nearest it."""
    xy = motion.joints[:, body.JOINT_NAMES.index("pelvis"), :2]  # (T, 2)
    centred = xy - xy.mean(0)
    _, vecs = torch.linalg.eigh(centred.T @ centred)
    long_axis = vecs[:, -1]
    cams = rig.centers[:, :2].cpu().to(torch.float64)
    az = torch.atan2(cams[:, 1], cams[:, 0]).sort().values
    gaps = torch.cat([az[1:] - az[:-1], (az[:1] + 2 * math.pi) - az[-1:]])
    k = int(gaps.argmax())
    target = float(az[k] + gaps[k] / 2)
    angle = target - math.atan2(float(long_axis[1]), float(long_axis[0]))
    c, s_ = math.cos(angle), math.sin(angle)
    turn = torch.tensor([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return Motion(joints=motion.joints @ turn.T, toes=motion.toes @ turn.T, fps=motion.fps, scale=motion.scale)


def make_capture(frames: int = 600, views: int = 4, size: tuple[int, int] = (480, 640), seed: int = 0,
                 motion: str | Path = "circle", fps: float = 25.0, *, background_frames: int = 60,
                 noise_sigma: float = 2.0, illumination_drift: float = 0.0, radius_m: float = 1.5,
                 speed_mps: float = 1.1, bvh_units: str | None = None, bvh_joint_map: dict[str, str] | None = None,
                 rig: CameraRig | None = None, device: torch.device | str | None = None) -> SyntheticCapture:
    """The built-in capture: a textured person walking, seen by calibrated cameras, with exact ground truth.

    Args:
        frames: number of frames T.
        views: number of cameras V (ignored when ``rig`` is given).
        size: (H, W) image size (ignored when ``rig`` is given).
        seed: chooses the person (proportions, skin, hair, clothes), the walk's variation and the sensor noise.
        motion: ``"circle"`` for the procedural walk around a circle, or the path of a BVH file (retargeted to
            our skeleton, resampled to ``fps``, looped with a cross-fade when shorter than ``frames``).
        fps: frame rate, Hz.
        background_frames: frames of the empty room (the same noise model), for background models; 0 for none.
        noise_sigma: sensor noise standard deviation, in 8-bit levels.
        illumination_drift: amplitude of a slow (20 s) change of the light, as a fraction (0 = steady).
        radius_m: radius of the circle walked (procedural walk).
        speed_mps: walking speed (procedural walk).
        bvh_units: units of the BVH file's offsets (``"m"``, ``"cm"``, ``"mm"``, ``"in"``, ``"ft"``, ``"cmu"`` for
            the CMU database's 1/0.45 inch); None guesses them from the leg length. A leg outside 0.55-1.25 m is
            refused (ValueError naming ``bvh_units``), never rendered as a wrongly sized person.
        bvh_joint_map: our joint name -> the BVH file's, for namings not recognised (``bvh.NEEDED_JOINTS``).
        rig: cameras to render with (inside the 12 m x 12 m room); default ``make_rig(views, size)``.
        device: where rendering runs and frames are returned (default: the CPU).

    Returns:
        ``SyntheticCapture`` with joints (T, J, 3) float64 metres in ``limbtorch.body.JOINT_NAMES`` order.
    """
    frames = _positive_int(frames, "frames")
    check_count(background_frames, "background_frames", 0)
    check_positive(fps, "fps", "a positive finite frame rate")
    check_non_negative(noise_sigma, "noise_sigma")
    if isinstance(illumination_drift, bool) or not isinstance(illumination_drift, (int, float)) or not (
            math.isfinite(illumination_drift)):
        raise ValueError(f"illumination_drift: expected a finite fraction, got {illumination_drift!r}")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise TypeError(f"seed: expected an int, got {type(seed).__name__} {seed!r}")
    if rig is not None and not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig or None, got {type(rig).__name__}")
    if rig is None:
        views = _positive_int(views, "views")
        if len(tuple(size)) != 2:
            raise ValueError(f"size: expected (H, W), got {size}")
        size = (_positive_int(size[0], "size[0] (H)"), _positive_int(size[1], "size[1] (W)"))
    subject = sample_subject(seed)
    if isinstance(motion, str) and motion == "circle":
        walk = walk_circle(frames, fps, subject, radius_m=radius_m, speed_mps=speed_mps, seed=seed)
        ring = max(4.6, radius_m + 3.1)
    elif isinstance(motion, (str, Path)):
        from limbtorch.synthetic.bvh import bvh_motion

        walk = bvh_motion(motion, frames, fps, subject, units=bvh_units, joint_map=bvh_joint_map)
        reach = float(walk.joints[:, body.JOINT_NAMES.index("pelvis"), :2].norm(dim=-1).max())
        ring = max(4.6, reach + 2.6)
    else:
        raise TypeError(f"motion: expected 'circle' or a BVH path, got {type(motion).__name__}")
    if rig is None:
        rig = make_rig(views, size, radius_m=min(ring, _MAX_RING_M), device=device)
    else:
        rig = rig.to(device=device, dtype=torch.float64)
    if not (isinstance(motion, str) and motion == "circle"):
        walk = _between_cameras(walk, rig)
    renderer = _Renderer(rig, subject, walk, total_frames=frames + background_frames, noise_sigma=noise_sigma,
                         illumination_drift=illumination_drift, seed=seed)
    return SyntheticCapture(rig, renderer, frames, background_frames)
