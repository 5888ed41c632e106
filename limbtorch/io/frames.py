"""Frame sources on disk: one video per camera (OpenCV) or one image folder per camera.

Both implement :class:`~limbtorch.capture.FrameSource`: ``len`` and ``read(indices) -> (B, V, 3, H, W)`` uint8
RGB (indices are positions 0 .. len-1; ``numbers`` holds each position's frame number), each view padded at the
bottom/right to the largest camera size. Videos that differ in length are cut to their common time span, image
folders to the frame numbers every folder holds (matched by the number in the file name, so one missing image does
not shift a camera and the frames after it keep their numbers), each with a warning. A missing or unreadable file
raises at open time.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = ["IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "ImageFolderFrames", "VideoFrames", "natural_key", "open_frames"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")
_SEEK_AHEAD = 8  # a forward jump up to this many frames is read through (grab) instead of seeking


def natural_key(path: Path) -> list[int | str]:
    """Sort key of a file name with its digit runs as numbers (frame_2 before frame_10)."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", path.name)]


def _pts_key(ms: float) -> int:
    return round(ms * 1000)  # microseconds: exact dictionary key for OpenCV's float milliseconds


def _unique_lookup(pts: list[float]) -> dict[int, int]:
    """Timestamp key -> decoded index, for timestamps that occur once."""
    keys = [_pts_key(p) for p in pts]
    counts: dict[int, int] = {}
    for k in keys:
        counts[k] = counts.get(k, 0) + 1
    return {k: d for d, k in enumerate(keys) if counts[k] == 1}


def _slots(pts: list[float], fps: float) -> np.ndarray:
    """(F,) int64 frame slot (timestamp * fps) of each decoded frame; decode order when fps is unknown.

    A timestamp that does not increase (decoders flushing the last delayed frame report 0) is taken as one
    frame period after the previous one.
    """
    if fps <= 0:
        return np.arange(len(pts))
    t = np.asarray(pts, dtype=np.float64) * fps / 1000.0  # (F,) in frame periods
    for k in range(1, t.size):  # timestamps of the index pass, not frame data
        if t[k] <= t[k - 1]:
            t[k] = t[k - 1] + 1
    return np.round(t).astype(np.int64)


def _synchronise(stamps: list[list[float]], rates: list[float], paths: list[Path]) -> Tensor:
    """(V, T) decoded index of each common slot per video; warns about cut and repeated frames."""
    slots = [_slots(p, f) for p, f in zip(stamps, rates, strict=True)]
    lo, hi = max(int(s[0]) for s in slots), min(int(s[-1]) for s in slots)
    if hi < lo:
        raise ValueError(f"videos: no common time span (frame slots {[(int(s[0]), int(s[-1])) for s in slots]}) in "
                         f"{[str(p) for p in paths]}")
    common = np.arange(lo, hi + 1)  # (T,)
    rows, longer, repeated = [], [], []
    for s, path in zip(slots, paths, strict=True):
        uniq, first = np.unique(s, return_index=True)  # keep the first frame of a slot
        pos = np.searchsorted(uniq, common, side="right") - 1  # (T,) last decoded slot <= each common slot
        rows.append(first[pos])
        extra = (lo - int(s[0]), int(s[-1]) - hi)
        if any(extra):
            longer.append(f"{path} (+{extra[0]} at the start, +{extra[1]} at the end)")
        held = int((~np.isin(common, uniq)).sum())
        if held:
            repeated.append(f"{path} ({held})")
    if longer:
        warnings.warn(f"videos differ in length: using the common {common.size} frames; longer: "
                      f"{', '.join(longer)}", stacklevel=4)
    if repeated:
        warnings.warn(f"videos with frames missing from the stream (the previous frame is repeated): "
                      f"{', '.join(repeated)}", stacklevel=4)
    return torch.from_numpy(np.stack(rows).astype(np.int64))


def _check_sizes(own: list[tuple[int, int]], sizes: Sequence[Sequence[int]] | None,
                 paths: Sequence[Path]) -> list[tuple[int, int]]:
    if sizes is None:
        return own
    sizes = [tuple(int(x) for x in s) for s in sizes]
    if len(sizes) != len(own):
        raise ValueError(f"sizes: expected {len(own)} (H, W) pairs (one per source), got {len(sizes)}")
    for p, o, s in zip(paths, own, sizes, strict=True):
        if o != s:
            raise ValueError(f"{p}: frame size (H, W) = {o}, but the camera's image_size is {s}")
    return sizes  # type: ignore[return-value]


class _PaddedSource:
    """Shared part: per-view sizes, padding to the largest, and BGR uint8 -> (3, H, W) RGB."""

    paths: list[Path]
    sizes: list[tuple[int, int]]
    length: int

    def __len__(self) -> int:
        return self.length

    @property
    def max_size(self) -> tuple[int, int]:
        """(H, W) of the padded frame."""
        return max(h for h, _ in self.sizes), max(w for _, w in self.sizes)

    def _alloc(self, count: int) -> Tensor:
        return torch.zeros(count, len(self.paths), 3, *self.max_size, dtype=torch.uint8)  # (B, V, 3, H, W)

    def _put(self, out: Tensor, b: int, v: int, bgr: np.ndarray, where: str) -> None:
        h, w = self.sizes[v]
        if bgr.shape[:2] != (h, w):
            raise ValueError(f"{where}: frame size (H, W) = {bgr.shape[:2]}, expected {(h, w)}")
        rgb = torch.from_numpy(np.ascontiguousarray(bgr[..., ::-1]))  # (h, w, 3)
        out[b, v, :, :h, :w] = rgb.permute(2, 0, 1)

    def _check_indices(self, indices: Sequence[int]) -> list[int]:
        idx = [int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < self.length]
        if bad:
            raise IndexError(f"indices: frames {bad[:5]} out of range for {self.length} frames")
        return idx


class VideoFrames(_PaddedSource):
    """V synchronised videos read lazily through OpenCV (``cv2.VideoCapture``), one per camera.

    Opening decodes through each video once (``grab``) to index its frames by timestamp. Frames are matched
    across cameras by timestamp slot (``round(pts * fps)``), not by decode order: containers with dropped or
    placeholder frames (e.g. Xvid AVIs with packed B-frames) decode fewer frames than their header says, and not
    always the same ones per camera. A slot missing inside a video repeats that video's previous frame. The
    capture spans the slots every video has; longer videos are cut, with a warning. Reads are sequential where
    the indices allow; jumps seek with ``CAP_PROP_POS_FRAMES`` and are verified by timestamp (OpenCV's seek can
    land one frame off in such files).

    Args:
        paths: V video files, in camera order.
        sizes: each camera's (H, W) (the rig's ``sizes``), checked against the videos; None: the videos' own.

    Attributes:
        sizes: each camera's (H, W). fps: frame rate of the first video (None when unknown).
        frame_counts: decodable frames per video. decoded: (V, T) int64; ``decoded[v, i] = d`` means frame i
            of the capture is decoded frame d of video v.
    """

    def __init__(self, paths: Sequence[str | Path], sizes: Sequence[Sequence[int]] | None = None) -> None:
        self.paths = [Path(p) for p in paths]
        if not self.paths:
            raise ValueError("paths: expected at least one video, got none")
        self._caps: list[cv2.VideoCapture | None] = [None] * len(self.paths)
        self._next = [0] * len(self.paths)  # decoded index the next grab returns
        own, rates, stamps = [], [], []
        for v, path in enumerate(self.paths):
            hw, fps, pts = self._index(v, path)
            own.append(hw)
            rates.append(fps)
            stamps.append(pts)
        self.sizes = _check_sizes(own, sizes, self.paths)
        self.fps: float | None = rates[0] if rates[0] > 0 else None
        self.frame_counts = [len(p) for p in stamps]
        self._lookup = [_unique_lookup(p) for p in stamps]
        self.decoded = _synchronise(stamps, rates, self.paths)  # (V, T)
        self.length = self.decoded.shape[1]
        self.numbers = list(range(self.length))

    def _open(self, v: int) -> cv2.VideoCapture:
        cap = self._caps[v]
        if cap is None:
            cap = cv2.VideoCapture(str(self.paths[v]))
            if not cap.isOpened():
                raise ValueError(f"{self.paths[v]}: cannot be opened as a video")
            self._caps[v], self._next[v] = cap, 0
        return cap

    def _index(self, v: int, path: Path) -> tuple[tuple[int, int], float, list[float]]:
        """((H, W) of frame 0, fps, timestamps in ms of every decodable frame); raises naming the path."""
        if not path.is_file():
            raise FileNotFoundError(f"{path}: video not found")
        cap = self._open(v)
        ok, frame = cap.read()
        if not ok or frame is None:
            raise ValueError(f"{path}: cannot be read as a video (no decodable frame)")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        pts = [cap.get(cv2.CAP_PROP_POS_MSEC)]
        while cap.grab():  # index pass: timestamps of every decodable frame
            pts.append(cap.get(cv2.CAP_PROP_POS_MSEC))
        cap.release()
        self._caps[v] = None
        return (int(frame.shape[0]), int(frame.shape[1])), fps, pts

    def _seek(self, v: int, d: int) -> None:
        """Position video v so the next grab returns decoded frame <= d (verified by timestamp)."""
        cap = self._open(v)
        for back in (0, 4, 16, 64, 256):
            target = d - back
            if target <= 0:
                break
            cap.set(cv2.CAP_PROP_POS_FRAMES, target)
            if cap.grab():
                got = self._lookup[v].get(_pts_key(cap.get(cv2.CAP_PROP_POS_MSEC)))
                if got is not None and got <= d:
                    self._next[v] = got + 1  # frame `got` is grabbed
                    return
        cap.release()  # from the start
        self._caps[v] = None
        self._open(v)

    def _read_decoded(self, v: int, d: int) -> np.ndarray:
        self._open(v)
        if not 0 <= d - self._next[v] <= _SEEK_AHEAD:
            self._seek(v, d)
        cap = self._caps[v]
        ok = True
        while ok and self._next[v] <= d:
            ok = cap.grab()
            self._next[v] += 1
        frame = cap.retrieve()[1] if ok else None
        if frame is None:
            self._next[v] = -(2**62)  # unknown position: seek next time
            raise ValueError(f"{self.paths[v]}: could not decode frame {d} (corrupt or truncated video?)")
        return frame

    def read(self, indices: Sequence[int]) -> Tensor:
        """(B, V, 3, H, W) uint8 RGB frames ``indices`` of every video, padded to the largest size."""
        idx = self._check_indices(indices)
        out = self._alloc(len(idx))
        order = sorted(range(len(idx)), key=idx.__getitem__)  # read forwards; repeated frames decoded once
        for v in range(len(self.paths)):  # I/O: decoding is sequential per video
            decoded = self.decoded[v].tolist()
            last, frame = None, None
            for b in order:
                d = decoded[idx[b]]
                if d != last:
                    frame, last = self._read_decoded(v, d), d
                self._put(out, b, v, frame, f"{self.paths[v]} frame {d}")
        return out

    def close(self) -> None:
        """Release the open video handles (they reopen on the next read)."""
        for v, cap in enumerate(self._caps):
            if cap is not None:
                cap.release()
            self._caps[v] = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001, S110 - interpreter shutdown
            pass

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_caps"] = [None] * len(self.paths)
        return state

    def __repr__(self) -> str:
        return f"VideoFrames(views={len(self.paths)}, frames={self.length}, sizes={self.sizes})"


class ImageFolderFrames(_PaddedSource):
    """V folders of images (``*.png``, ``*.jpg``; natural sort order: 2 before 10), one folder per camera.

    Args:
        folders: V folders, in camera order.
        sizes: each camera's (H, W), checked against the first image; None: the images' own.

    Attributes:
        numbers: each frame's number, the last digit run of its file names (``000005.png`` is frame 5, whatever is
            missing before it), the numbers every folder holds; folders whose names hold no numbers at all are
            numbered 0, 1, ... in natural order (every folder or none).
        files: per folder, the file of each frame.
    """

    def __init__(self, folders: Sequence[str | Path], sizes: Sequence[Sequence[int]] | None = None) -> None:
        self.paths = [Path(f) for f in folders]
        if not self.paths:
            raise ValueError("folders: expected at least one image folder, got none")
        numbered: list[dict[int, Path]] = []
        own = []
        for folder in self.paths:
            if not folder.is_dir():
                raise FileNotFoundError(f"{folder}: image folder not found")
            files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                           key=natural_key)
            if not files:
                raise ValueError(f"{folder}: no {'/'.join(IMAGE_SUFFIXES)} images in the folder")
            numbered.append(_number_files(folder, files))
            first = next(iter(numbered[-1].values()))
            image = cv2.imread(str(first), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{first}: cannot be read as an image (corrupt or truncated file?)")
            own.append((int(image.shape[0]), int(image.shape[1])))
        self.sizes = _check_sizes(own, sizes, self.paths)
        plain = [folder.name for folder, files in zip(self.paths, numbered, strict=True)
                 if not any(re.search(r"\d", p.stem) for p in files.values())]
        if plain and len(plain) < len(self.paths):
            raise ValueError(f"image folders: {', '.join(plain)} name their images without frame numbers and the "
                             "others with; expected the same naming in every folder")
        self.numbers = _common_numbers(numbered, self.paths)
        self.files: list[list[Path]] = [[files[n] for n in self.numbers] for files in numbered]
        self.length = len(self.numbers)
        self.fps: float | None = None

    def read(self, indices: Sequence[int]) -> Tensor:
        """(B, V, 3, H, W) uint8 RGB images ``indices`` of every folder, padded to the largest size."""
        idx = self._check_indices(indices)
        out = self._alloc(len(idx))
        for v, files in enumerate(self.files):  # I/O: one image file per frame and view
            for b, i in enumerate(idx):
                img = cv2.imread(str(files[i]), cv2.IMREAD_COLOR)
                if img is None:  # truncated, corrupt or deleted since the folder was opened
                    raise ValueError(f"{files[i]}: cannot be read as an image (corrupt or truncated file?)")
                self._put(out, b, v, img, str(files[i]))
        return out

    def __repr__(self) -> str:
        return f"ImageFolderFrames(views={len(self.paths)}, frames={self.length}, sizes={self.sizes})"


def _number_files(folder: Path, files: list[Path]) -> dict[int, Path]:
    """Frame number -> file of one folder, ascending: the last digit run of each file name (``000005.png`` and
    ``frame_5.jpg`` are frame 5). A folder whose names hold no numbers is numbered in natural order; files without
    a number among numbered ones are left out with a warning; two files claiming one number raise ValueError."""
    runs = [re.findall(r"\d+", p.stem) for p in files]
    if not any(runs):
        return dict(enumerate(files))
    loose = [p.name for p, r in zip(files, runs, strict=True) if not r]
    if loose:
        warnings.warn(f"{folder}: {', '.join(loose[:3])}{' ...' if len(loose) > 3 else ''} hold no frame number in "
                      "the name; left out", stacklevel=4)
    out: dict[int, Path] = {}
    for path, run in zip(files, runs, strict=True):
        if run:
            number = int(run[-1])
            if number in out:
                raise ValueError(f"{folder}: {out[number].name} and {path.name} both name frame {number}")
            out[number] = path
    return dict(sorted(out.items()))


def _common_numbers(numbered: list[dict[int, Path]], folders: list[Path]) -> list[int]:
    """The frame numbers every folder holds, ascending; warns naming what some folders lack, raises when no frame
    is in all of them."""
    sets = [set(n) for n in numbered]
    common = sorted(set.intersection(*sets))
    union = set().union(*sets)
    if len(common) == len(union):
        return common
    if not common:
        raise ValueError(f"image folders: no frame number is in every folder ({', '.join(map(str, folders))})")
    name = {n: files[n].stem for files in reversed(numbered) for n in files}  # a file name of each number
    lacking = []
    for folder, s in zip(folders, sets, strict=True):
        missing = sorted(union - s)
        if missing:
            shown = ", ".join(name[n] for n in missing[:3])
            lacking.append(f"{folder.name} lacks {shown}{' ...' if len(missing) > 3 else ''}")
    warnings.warn(f"image folders hold different frames: using the {len(common)} that every folder has, matched by "
                  f"frame number; {'; '.join(lacking)}", stacklevel=4)
    return common


def open_frames(paths: Sequence[str | Path], sizes: Sequence[Sequence[int]] | None = None
                ) -> VideoFrames | ImageFolderFrames:
    """A frame source for V paths: all video files (:class:`VideoFrames`) or all folders (image folders)."""
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"{p}: video or image folder not found")
    dirs = [p.is_dir() for p in paths]
    if all(dirs):
        return ImageFolderFrames(paths, sizes)
    if any(dirs):
        raise ValueError(f"paths: expected all video files or all image folders, got a mix: {[str(p) for p in paths]}")
    return VideoFrames(paths, sizes)
