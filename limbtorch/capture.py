"""``Capture``: a camera rig with synchronised frames, optional background frames and optional 3D joints."""

from __future__ import annotations

import operator
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor

from limbtorch._check import check_count, check_shape, check_tensor
from limbtorch.cameras import CameraRig
from limbtorch.io import ordinary_mode
from limbtorch.io.calibration import read_calibration, write_calibration
from limbtorch.io.frames import ImageFolderFrames, natural_key, open_frames
from limbtorch.io.joints import read_joints, write_joints

__all__ = ["Capture", "FrameSource", "TensorFrames", "FrameIndex", "match_videos"]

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
        """A capture held in memory: frames (T, V, 3, H, W) uint8, background (T', V, 3, H, W) uint8, with V and
        (H, W) = ``rig.max_image_size`` those of the rig."""
        if not isinstance(rig, CameraRig):
            raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
        h, w = rig.max_image_size
        check_shape(frames, f"T {rig.num_views} 3 {h} {w}", "frames")
        if background is not None:
            check_shape(background, f"T {rig.num_views} 3 {h} {w}", "background")
        bg = TensorFrames(background, "background") if background is not None else None
        return cls(rig, TensorFrames(frames, "frames"), background=bg, joints=joints, joint_names=joint_names,
                   fps=fps)

    @classmethod
    def from_files(cls, *, calibration: str | Path | Sequence[str | Path], videos: Sequence[str | Path],
                   backgrounds: Sequence[str | Path] | None = None, joints: str | Path | None = None,
                   units: str | None = None, fps: float | None = None) -> Capture:
        """A capture from calibration, video (or image-folder) and joints files.

        Args:
            calibration: one file for all cameras (limbtorch JSON, OpenCV/EasyMocap YAML, Middlebury par), or a
                list of per-camera OpenCV files (``camN/config.xml``) in camera order.
            videos: V video files (or V image folders), in camera order; they give the image sizes when the
                calibration has none, and must match its sizes when it has.
            backgrounds: V videos or image folders of the empty scene, or None.
            joints: a ``joints.npz`` (names, positions (T, J, 3) metres, optional fps), T = frame count; or None.
            units: translation units of the calibration ("m", "cm", "mm"); limbtorch JSON carries its own.
            fps: frame rate in Hz; default: the joints file's, else the first video's.

        Returns:
            A lazy capture: frames are decoded on ``cap.frames(...)``.
        """

        videos = [Path(v) for v in _as_list(videos, "videos")]
        if not isinstance(calibration, (str, Path)):
            calibration = [Path(c) for c in calibration]
            if len(calibration) != len(videos):
                raise ValueError(f"calibration: expected one file per video ({len(videos)}), got {len(calibration)}")
        frames = open_frames(videos)

        def video_sizes(names: tuple[str, ...]) -> list[tuple[int, int]]:
            if len(names) != len(videos):
                raise ValueError(f"videos: expected {len(names)} videos (one per camera {names}), got {len(videos)}")
            return frames.sizes

        rig = read_calibration(calibration, units=units, image_size=video_sizes)
        return cls._assemble(rig, frames, backgrounds, joints, fps)

    @classmethod
    def open(cls, folder: str | Path, *, units: str | None = None, trial: str | None = None) -> Capture:
        """Open a capture folder.

        Layouts (DESIGN.md "Capture folder"): ``calibration.json`` (or ``calibration.toml/.yml/.xml``, or
        ``intri.yml`` + ``extri.yml``); ``video/<cam>.mp4|.avi`` or ``frames/<cam>/*.png``; optional
        ``background/<cam>.mp4|.avi`` or ``background/<cam>/*.png``; optional ``joints.npz``. Cameras are
        matched by name, in calibration order. Also one folder per camera holding ``config.xml``,
        ``video.avi|.mp4`` and optionally ``background.avi|.mp4`` (the Utrecht layout; units default "mm").

        Session folders of other tools (no background frames; silhouettes then come from ``masks=``):

        - a Pose2Sim trial: ``videos/`` with one video (or image folder) per camera, and ``calibration/Calib*.toml``
          in the trial folder or up to two folders above it (the session's);
        - an anipose session: ``videos-raw/<trial>-cam<X>.mp4`` ... and ``calibration.toml`` (or
          ``calibration/calibration.toml``); ``trial`` picks one when ``videos-raw/`` holds several.

        Their videos are matched to the calibration's cameras by name: the whole name (``cam01.mp4`` for camera
        "cam01"), or the id after "cam" (``vid1-camA.mp4`` for camera "A", ``cam1.mp4`` for "cam_01").

        Args:
            folder: the capture folder.
            units: translation units of an OpenCV calibration (default "m"; "mm" for the per-camera layout).
            trial: the anipose trial to open (the video names' part before ``-cam<X>``).
        """

        root = Path(folder)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: capture folder not found")
        session = _session_layout(root)
        if session is not None:
            calib, media_dir = session
            joints = root / "joints.npz" if (root / "joints.npz").is_file() else None
            cams: dict[str, object] = {}

            def session_sizes(names: tuple[str, ...]) -> list[tuple[int, int]]:
                cams["frames"] = open_frames(match_videos(names, media_dir, trial=trial))
                return cams["frames"].sizes  # type: ignore[union-attr]

            rig = read_calibration(calib, units=units, image_size=session_sizes)
            return cls._assemble(rig, cams["frames"], None, joints, None)  # type: ignore[arg-type]
        if trial is not None:
            raise ValueError(f"trial: only anipose sessions (videos-raw/) have trials; {root} is not one")
        calib = _find_calibration(root)
        joints = root / "joints.npz" if (root / "joints.npz").is_file() else None
        if calib is None:
            cams = _per_camera_folders(root)
            videos = [_find_media(c, "video", required=True) for c in cams]
            bgs = [_find_media(c, "background", required=False) for c in cams]
            return cls.from_files(calibration=[c / "config.xml" for c in cams], videos=videos,
                                  backgrounds=_all_or_none(bgs, [c.name for c in cams]), joints=joints,
                                  units="mm" if units is None else units)
        found: dict[str, object] = {}

        def video_sizes(names: tuple[str, ...]) -> list[tuple[int, int]]:
            found["names"] = names
            found["frames"] = open_frames([_camera_media(root, ("video", "frames"), n, True) for n in names])
            return found["frames"].sizes  # type: ignore[union-attr]

        rig = read_calibration(calib, units=units, image_size=video_sizes)
        _warn_unused_media(root, ("video", "frames", "background"), rig.names)
        bgs = [_camera_media(root, ("background",), n, False) for n in rig.names]
        return cls._assemble(rig, found["frames"], _all_or_none(bgs, rig.names), joints, None)  # type: ignore[arg-type]

    @classmethod
    def _assemble(cls, rig: CameraRig, frames: FrameSource, backgrounds: Sequence[str | Path | None] | None,
                  joints: str | Path | None, fps: float | None) -> Capture:

        bg = None
        if backgrounds is not None:
            backgrounds = _as_list(backgrounds, "backgrounds")
            if len(backgrounds) != rig.num_views:
                raise ValueError(f"backgrounds: expected {rig.num_views} (one per camera), got {len(backgrounds)}")
            bg = open_frames(backgrounds, rig.sizes)  # type: ignore[arg-type]
        names, positions = None, None
        if joints is not None:
            names, positions, joints_fps = read_joints(joints)
            numbers = list(getattr(frames, "numbers", range(len(frames))))
            by_number = isinstance(frames, ImageFolderFrames) and numbers[0] == 0 and positions.shape[0] > numbers[-1]
            if positions.shape[0] != len(frames) and by_number:
                positions = positions[numbers]  # images some camera lacks: row n is frame n, the rows of those present
            if positions.shape[0] != len(frames):
                raise ValueError(f"{joints}: positions: expected {len(frames)} frames (those of the videos), got "
                                 f"{positions.shape[0]}")
            fps = fps if fps is not None else joints_fps
        fps = fps if fps is not None else getattr(frames, "fps", None)
        return cls(rig, frames, background=bg, joints=positions, joint_names=names, fps=fps)

    def save(self, folder: str | Path, *, overwrite: bool = False, chunk: int = 16) -> Path:
        """Write the capture as a capture folder: calibration.json, frames/<cam>/000000.png ... (lossless PNG,
        each view cropped to its own size), background/<cam>/*.png if any, joints.npz if any.

        Everything is written into a temporary folder beside ``folder`` and renamed at the end, so a failure
        never leaves a half-written capture.

        Args:
            folder: target folder; must not exist unless ``overwrite``.
            overwrite: replace an existing folder (only after the new one is complete).
            chunk: frames decoded per read (memory bound: chunk * V * 3 * H * W bytes).
        """

        check_count(chunk, "chunk")
        target = Path(folder)
        if target.exists() and not overwrite:
            raise FileExistsError(f"{target}: already exists (pass overwrite=True to replace it)")
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
        try:
            os.chmod(tmp, ordinary_mode(folder=True))  # mkdtemp makes 0700
            write_calibration(tmp / "calibration.json", self.rig.to("cpu", torch.float64))
            _write_pngs(tmp / "frames", self.rig, self._frames, len(self), chunk)
            if self.has_background:
                _write_pngs(tmp / "background", self.rig, self._background, len(self._background), chunk)
            if self.joints is not None:
                write_joints(tmp / "joints.npz", self.joint_names, self.joints, self.fps)  # type: ignore[arg-type]
            if target.exists():
                old = target.with_name(f".{target.name}.old")
                os.replace(target, old)
                os.replace(tmp, target)
                shutil.rmtree(old)
            else:
                os.replace(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def frame_numbers(self) -> list[int]:
        """Each frame's number, by position: an image folder's file numbers (``000005.png`` is frame 5 even when
        an earlier image is missing; ``frames(i)`` reads position i), 0, 1, ... for videos and tensors."""
        return list(getattr(self._frames, "numbers", range(len(self))))

    @property
    def has_background(self) -> bool:
        """Whether background-only frames are available."""
        return self._background is not None and len(self._background) > 0

    def frames(self, index: FrameIndex) -> Tensor:
        """(B, V, 3, H, W) uint8 RGB frames, read lazily; an int index gives B = 1."""
        return self._frames.read(frame_indices(index, len(self), "index"))

    @property
    def num_background_frames(self) -> int:
        """Number of background-only frames (0 when there are none)."""
        return len(self._background) if self._background is not None else 0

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


def frame_indices(index: FrameIndex, length: int, name: str) -> list[int]:
    """Frame numbers in [0, length) from an int, slice, or sequence (or integer tensor/array) of ints;
    negative ones count from the end. TypeError for anything else (floats, bools, strings), IndexError naming
    ``name`` for numbers out of range."""
    expected = f"{name}: expected an int, slice or sequence of ints"
    if isinstance(index, (bool, str, bytes)) or (isinstance(index, Tensor) and (
            index.dtype == torch.bool or index.is_floating_point() or index.is_complex())):
        raise TypeError(f"{expected}, got {type(index).__name__} {index!r:.40}")
    if isinstance(index, Tensor):
        index = index.item() if index.dim() == 0 else index.flatten().tolist()
    if isinstance(index, slice):
        return list(range(length))[index]
    try:
        single = operator.index(index)  # ints, numpy integers (not floats: 1.7 is no frame number)
    except TypeError:
        single = None
    if single is not None:
        if not -length <= single < length:
            raise IndexError(f"{name}: frame {single} out of range for {length} frames")
        return [single % length]
    try:
        out = [_frame_number(i) for i in index]  # sequences, numpy arrays
    except TypeError as err:
        raise TypeError(f"{expected}, got {type(index).__name__} ({err})") from err
    bad = [i for i in out if not -length <= i < length]
    if bad:
        raise IndexError(f"{name}: frames {bad[:5]} out of range for {length} frames")
    return [i % length for i in out]


def _frame_number(i: object) -> int:
    if isinstance(i, bool):
        raise TypeError("holding a bool")
    try:
        return operator.index(i)
    except TypeError:
        raise TypeError(f"holding a {type(i).__name__}") from None


def _all_or_none(media: list[Path | None], names: Sequence[str]) -> list[Path | None] | None:
    """Background media of every camera, or None (with a warning naming the cameras without, if some have)."""
    if all(media):
        return media
    if any(media):
        lacking = [n for n, m in zip(names, media, strict=True) if m is None]
        warnings.warn(f"background: cameras {lacking} have no background frames: the capture has none",
                      stacklevel=3)
    return None


def _as_list(paths: object, name: str) -> list:
    if isinstance(paths, (str, Path)) or not isinstance(paths, Sequence):
        raise TypeError(f"{name}: expected a list of paths (one per camera), got {type(paths).__name__}")
    if not paths:
        raise ValueError(f"{name}: expected one path per camera, got an empty list")
    return list(paths)


_VIDEO_EXTS = (".mp4", ".avi", ".mov", ".mkv", ".webm")


def _find_calibration(root: Path) -> Path | None:
    for name in ("calibration.json", "calibration.toml", "calibration.yml", "calibration.yaml", "calibration.xml"):
        if (root / name).is_file():
            return root / name
    if (root / "intri.yml").is_file():
        return root
    return None


def _session_layout(root: Path) -> tuple[Path, Path] | None:
    """(calibration file, videos folder) of a Pose2Sim trial or an anipose session folder, or None."""
    if (root / "videos-raw").is_dir():  # anipose
        for calib in (root / "calibration.toml", root / "calibration" / "calibration.toml"):
            if calib.is_file():
                return calib, root / "videos-raw"
        raise FileNotFoundError(f"{root}: an anipose session (videos-raw/) needs calibration.toml or "
                                "calibration/calibration.toml")
    if (root / "videos").is_dir() and _find_calibration(root) is None:  # Pose2Sim
        for folder in (root, root.parent, root.parent.parent):
            found = sorted((folder / "calibration").glob("Calib*.toml")) if (folder / "calibration").is_dir() else []
            if len(found) > 1:
                raise ValueError(f"{folder / 'calibration'}: several calibrations {[f.name for f in found]}; keep one")
            if found:
                return found[0], root / "videos"
        raise FileNotFoundError(f"{root}: a Pose2Sim trial (videos/) needs calibration/Calib*.toml in it or in one "
                                "of the two folders above it")
    return None


_CAMERA_ID = re.compile(r"cam(?:era)?[\s_\-]*([a-z0-9]+)$", re.IGNORECASE)


def _camera_id(text: str) -> str:
    """What names a camera: the id after a trailing "cam" ("A" of "vid1-camA", "1" of "cam_01"), else the text;
    lower case, numbers without leading zeros."""
    found = _CAMERA_ID.search(text)
    ident = (found.group(1) if found else re.sub(r"[^a-z0-9]", "", text.lower())).lower()
    return str(int(ident)) if ident.isdigit() else ident


def match_videos(names: Sequence[str], folder: str | Path, *, trial: str | None = None) -> list[Path]:
    """Each camera's video (or image folder) in ``folder``, in camera order, matched by name.

    A file or folder matches camera ``n`` when its stem equals ``n`` or its camera id (the part after a trailing
    "cam", numbers compared as numbers) equals ``n``'s. What precedes the camera part of a name is its trial
    (anipose's ``vid1`` of ``vid1-camA.mp4``); with several trials, ``trial`` must pick one.

    Raises:
        ValueError naming the cameras and files when a camera has no video, or more than one, or the trials
        are ambiguous.
    """
    folder = Path(folder)
    media = sorted((p for p in folder.iterdir() if not p.name.startswith(".") and
                    (p.is_dir() or p.suffix.lower() in _VIDEO_EXTS)), key=natural_key)
    labels = []  # (stem, camera id or None, trial) of each file or folder
    for m in media:
        stem = m.stem if m.is_file() else m.name
        camera = _CAMERA_ID.search(stem)
        labels.append((stem, None if camera is None else _camera_id(stem),
                       "" if camera is None else stem[: camera.start()].rstrip(" _-")))
    found: dict[str, list[tuple[str, Path]]] = {}
    for name in names:
        ident = _camera_id(name)
        found[name] = [("", m) if stem == name else (trial_of, m)
                       for m, (stem, camera, trial_of) in zip(media, labels, strict=True)
                       if stem == name or (camera is not None and camera == ident)]
    trials = sorted({t for hits in found.values() for t, _ in hits}, key=lambda t: natural_key(Path(t)))
    if trial is not None and trial not in trials:
        raise ValueError(f"trial: {folder} has no trial {trial!r}; it has {trials}")
    if trial is None and len(trials) > 1:
        raise ValueError(f"trial: {folder} holds the trials {trials}; pass trial= (Capture.open) to pick one")
    want = trial if trial is not None else (trials[0] if trials else "")
    out = []
    for name, hits in found.items():
        mine = [m for t, m in hits if t == want]
        if len(mine) != 1:
            what = "no video" if not mine else f"several videos {[m.name for m in mine]}"
            raise ValueError(f"{folder}: camera {name!r} has {what} (cameras {list(names)}; files "
                             f"{[m.name for m in media]})")
        out.append(mine[0])
    return out


def _per_camera_folders(root: Path) -> list[Path]:
    dirs = sorted((d for d in root.iterdir() if d.is_dir()), key=natural_key)
    cams = [d for d in dirs if (d / "config.xml").is_file()]
    orphans = [d for d in dirs if d not in cams and _find_media(d, "video", required=False)]
    if cams and orphans:  # a camera folder that lost its calibration must not drop out silently
        raise FileNotFoundError(f"{orphans[0] / 'config.xml'}: not found (the folder holds a video, as the camera "
                                f"folders {[c.name for c in cams]} do)")
    if not cams:
        raise FileNotFoundError(f"{root}: no calibration.json (or calibration.yml/.xml, intri.yml + extri.yml) and "
                                "no per-camera folders with config.xml")
    return cams


def _find_media(cam_dir: Path, stem: str, required: bool) -> Path | None:
    """``<cam_dir>/<stem>.avi|.mp4|…`` (per-camera folder layout)."""
    for ext in _VIDEO_EXTS:
        if (cam_dir / f"{stem}{ext}").is_file():
            return cam_dir / f"{stem}{ext}"
    if required:
        raise FileNotFoundError(f"{cam_dir}: no {stem}{'|'.join(_VIDEO_EXTS)}")
    return None


def _camera_media(root: Path, dirs: Sequence[str], cam: str, required: bool) -> Path | None:
    """``<root>/<dir>/<cam>.mp4|.avi|…`` or the image folder ``<root>/<dir>/<cam>/``, first found in ``dirs``."""
    for d in dirs:
        for ext in _VIDEO_EXTS:
            if (root / d / f"{cam}{ext}").is_file():
                return root / d / f"{cam}{ext}"
        if (root / d / cam).is_dir():
            return root / d / cam
    if required:
        tried = ", ".join(f"{d}/{cam}.mp4|.avi or {d}/{cam}/" for d in dirs)
        raise FileNotFoundError(f"{root}: no frames for camera {cam!r} (looked for {tried})")
    return None


def _warn_unused_media(root: Path, dirs: Sequence[str], names: Sequence[str]) -> None:
    """Warn naming the videos and image folders under ``root/<dir>/`` of no calibrated camera (a calibration with
    fewer cameras than the capture's recordings opens as the smaller rig)."""
    known = set(names)
    unused = sorted(f"{d}/{p.name}" for d in dirs if (root / d).is_dir() for p in (root / d).iterdir()
                    if (p.is_dir() or p.suffix.lower() in _VIDEO_EXTS) and (p.stem if p.is_file() else p.name)
                    not in known and not p.name.startswith("."))
    if unused:
        warnings.warn(f"{root}: {', '.join(unused)} belong to no camera of the calibration ({', '.join(names)}); "
                      "left out", stacklevel=3)


def _write_pngs(folder: Path, rig: CameraRig, source: FrameSource, count: int, chunk: int) -> None:
    """Write frames of ``source`` as ``folder/<cam>/000000.png``, each view cropped to its own (H, W)."""
    import cv2

    dirs = [folder / name for name in rig.names]
    for d in dirs:
        d.mkdir(parents=True)
    for start in range(0, count, chunk):  # memory chunks
        block = source.read(list(range(start, min(start + chunk, count)))).cpu()  # (b, V, 3, H, W)
        bgr = block.flip(2).permute(0, 1, 3, 4, 2).numpy()  # (b, V, H, W, 3)
        for b in range(bgr.shape[0]):  # I/O: one PNG per frame and view
            for v, (h, w) in enumerate(rig.sizes):
                path = dirs[v] / f"{start + b:06d}.png"
                if not cv2.imwrite(str(path), bgr[b, v, :h, :w]):
                    raise OSError(f"{path}: could not write PNG")
