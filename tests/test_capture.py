"""Capture.open / from_files / save, video and image-folder frame sources, joints files, the Utrecht capture."""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import limbtorch as lt
import limbtorch.capture as capture_module
from limbtorch.cameras import CameraRig
from limbtorch.capture import Capture
from limbtorch.io import write_calibration
from limbtorch.io.frames import ImageFolderFrames, VideoFrames, open_frames
from limbtorch.io.joints import read_joints, write_joints
from tests.conftest import data_path
from tests.test_io_calibration import assert_rig_equal, make_rig

UTRECHT_CAMS = ("cam1", "cam2", "cam3", "cam4")


def synthetic_capture(frames: int = 5, background: int = 3, joints: bool = True, seed: int = 0) -> Capture:
    """In-memory capture of 3 cameras of sizes (480, 640), (486, 644), (240, 320), random pixels in each view's
    own image and zeros in the padding."""
    rig = make_rig()
    g = torch.Generator().manual_seed(seed)
    h, w = rig.max_image_size
    valid = Capture.from_tensors(rig, torch.zeros(1, 3, 3, h, w, dtype=torch.uint8)).valid_pixels()  # (V, H, W)

    def pixels(n: int) -> torch.Tensor:
        x = torch.randint(0, 256, (n, 3, 3, h, w), generator=g, dtype=torch.uint8)
        return x * valid[None, :, None]  # (n, V, 3, H, W), zero padding

    pos = None
    if joints:
        pos = torch.randn(frames, 4, 3, generator=g, dtype=torch.float64)
        pos[1, 2] = float("nan")  # a missing joint
    return Capture.from_tensors(rig, pixels(frames), background=pixels(background) if background else None,
                                joints=pos, joint_names=("head_top", "neck", "pelvis", "left_knee") if joints else None,
                                fps=25.0 if joints else None)


def write_video(path: Path, levels: list[int], size: tuple[int, int] = (48, 64), fps: float = 25.0) -> Path:
    """An MJPG .avi whose frame k is uniformly grey at ``levels[k]`` (MJPG keeps flat images within +-2)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (size[1], size[0]))
    assert writer.isOpened()
    for level in levels:
        writer.write(np.full((*size, 3), level, np.uint8))
    writer.release()
    return path


def grey_levels(frames: torch.Tensor) -> torch.Tensor:
    """(B, V) mean of each view's own top-left 16x16 block."""
    return frames[..., :16, :16].float().mean((-3, -2, -1))


# ------------------------------------------------------------------------------------------- save / open
def test_save_open_round_trip_with_two_sizes(tmp_path: Path) -> None:
    cap = synthetic_capture()
    out = cap.save(tmp_path / "capture")
    assert (out / "calibration.json").is_file() and (out / "joints.npz").is_file()
    assert sorted(p.name for p in (out / "frames").iterdir()) == sorted(cap.rig.names)
    first = cv2.imread(str(out / "frames" / "side" / "000000.png"))
    assert first.shape == (240, 320, 3)  # each view cropped to its own size
    back = Capture.open(out)
    assert_rig_equal(back.rig, cap.rig)
    assert len(back) == len(cap) and back.rig.sizes == ((480, 640), (486, 644), (240, 320))
    assert torch.equal(back.frames(slice(None)), cap.frames(slice(None)))  # lossless PNG, padded back
    assert torch.equal(back.frames([4, 0, 4]), cap.frames([4, 0, 4]))
    assert torch.equal(back.background(), cap.background())
    torch.testing.assert_close(back.joints, cap.joints, equal_nan=True, rtol=0, atol=0)
    assert back.joint_names == cap.joint_names and back.fps == 25.0
    assert torch.equal(back.valid_pixels(), cap.valid_pixels())
    assert not back.frames(0)[0, 2, :, 240:, :].any()  # padding of the small view stays zero


def test_save_without_background_or_joints(tmp_path: Path) -> None:
    cap = synthetic_capture(frames=2, background=0, joints=False)
    back = Capture.open(cap.save(tmp_path / "c"))
    assert not back.has_background and back.num_background_frames == 0 and back.joints is None
    assert torch.equal(back.frames([1, 0]), cap.frames([1, 0]))


def test_save_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cap = synthetic_capture(frames=2)

    def fail(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(capture_module, "write_joints", fail)  # fails after frames and background are written
    with pytest.raises(OSError, match="disk full"):
        cap.save(tmp_path / "c")
    assert list(tmp_path.iterdir()) == []  # neither the target nor the temporary folder is left
    monkeypatch.undo()
    cap.save(tmp_path / "c")
    with pytest.raises(FileExistsError, match="already exists"):
        cap.save(tmp_path / "c")
    other = synthetic_capture(frames=3, seed=1)
    other.save(tmp_path / "c", overwrite=True)
    assert len(Capture.open(tmp_path / "c")) == 3
    assert [p.name for p in tmp_path.iterdir()] == ["c"]


def test_open_video_folder_layout(tmp_path: Path) -> None:
    rig = make_rig(("b", "a")).select([0, 1])
    rig = type(rig)(rig.K, rig.dist, rig.R, rig.t, torch.tensor([[48, 64], [32, 40]]), rig.names)
    root = tmp_path / "cap"
    (root / "video").mkdir(parents=True)
    (root / "background").mkdir()
    write_calibration(root / "calibration.json", rig)
    write_video(root / "video" / "b.avi", [10, 30, 50, 70], (48, 64))
    write_video(root / "video" / "a.avi", [110, 130, 150, 170], (32, 40))
    write_video(root / "background" / "b.avi", [200, 210], (48, 64))
    write_video(root / "background" / "a.avi", [220, 230], (32, 40))
    cap = Capture.open(root)
    assert cap.rig.names == ("b", "a") and len(cap) == 4 and cap.fps == 25.0
    levels = grey_levels(cap.frames([3, 0, 2]))  # (3, 2): out of order, seeks back
    torch.testing.assert_close(levels, torch.tensor([[70.0, 170], [10, 110], [50, 150]]), atol=3, rtol=0)
    assert cap.frames(0).shape == (1, 2, 3, 48, 64)
    assert not cap.frames(1)[0, 1, :, 32:, :].any() and not cap.frames(1)[0, 1, :, :, 40:].any()  # padding
    torch.testing.assert_close(grey_levels(cap.background()), torch.tensor([[200.0, 220], [210, 230]]), atol=3,
                               rtol=0)
    (root / "video" / "a.avi").unlink()
    with pytest.raises(FileNotFoundError, match="camera 'a'"):
        Capture.open(root)


def test_open_opencv_calibration_takes_sizes_from_videos(tmp_path: Path) -> None:
    from tests.test_io_calibration import write_fs

    rig = make_rig(("b", "a")).select([0, 1])
    entries: dict = {"names": list(rig.names)}
    for v, n in enumerate(rig.names):
        entries |= {f"K_{n}": rig.K[v].numpy(), f"dist_{n}": rig.dist[v].numpy()[None],
                    f"R_{n}": cv2.Rodrigues(rig.R[v].numpy())[0], f"T_{n}": rig.t[v].numpy()[:, None]}
    root = tmp_path / "cap"
    (root / "frames" / "a").mkdir(parents=True)
    (root / "frames" / "b").mkdir()
    write_fs(root / "calibration.yml", entries)  # no image sizes in the file
    for k in range(2):
        cv2.imwrite(str(root / "frames" / "b" / f"{k:06d}.png"), np.full((20, 30, 3), k, np.uint8))
        cv2.imwrite(str(root / "frames" / "a" / f"{k:06d}.png"), np.full((10, 40, 3), k, np.uint8))
    cap = Capture.open(root)
    assert cap.rig.names == ("b", "a") and cap.rig.sizes == ((20, 30), (10, 40)) and len(cap) == 2
    assert cap.frames(1).shape == (1, 2, 3, 20, 40)


def test_open_size_mismatch_and_missing(tmp_path: Path) -> None:
    rig = make_rig().select([2])  # (240, 320)
    root = tmp_path / "cap"
    (root / "video").mkdir(parents=True)
    write_calibration(root / "calibration.json", rig)
    write_video(root / "video" / "side.avi", [10, 20], (48, 64))
    with pytest.raises(ValueError, match=r"image_size: the file says \(240, 320\), image_size= says \(48, 64\)"):
        Capture.open(root)
    with pytest.raises(FileNotFoundError, match="capture folder not found"):
        Capture.open(tmp_path / "nothere")
    with pytest.raises(FileNotFoundError, match="no calibration.json"):
        Capture.open(root / "video")


# ------------------------------------------------------------------------------------------- frame sources
def test_videos_of_unequal_length_warn(tmp_path: Path) -> None:
    a = write_video(tmp_path / "a.avi", [10, 30, 50, 70, 90])
    b = write_video(tmp_path / "b.avi", [110, 130, 150, 170, 190, 210, 230])
    with pytest.warns(UserWarning, match=r"differ in length: using the common 5 frames; longer: .*b.avi \(\+0 at the "
                                         r"start, \+2 at the end\)"):
        src = VideoFrames([a, b])
    assert len(src) == 5 and src.frame_counts == [5, 7]
    torch.testing.assert_close(grey_levels(src.read([4, 1])), torch.tensor([[90.0, 190], [30, 130]]), atol=3, rtol=0)
    with pytest.raises(IndexError, match="out of range"):
        src.read([5])


def test_video_seek_is_sequential_read(tmp_path: Path) -> None:
    levels = [(7 * k) % 250 for k in range(40)]
    src = VideoFrames([write_video(tmp_path / "a.avi", levels)])
    order = [39, 0, 20, 21, 22, 5, 38, 1, 30, 30]  # back, forward jumps, sequential runs, repeats
    got = grey_levels(src.read(order))[:, 0]
    torch.testing.assert_close(got, torch.tensor([float(levels[i]) for i in order]), atol=3, rtol=0)


def test_frame_source_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing.avi: video not found"):
        VideoFrames([tmp_path / "missing.avi"])
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"not a video at all")
    with pytest.raises(ValueError, match="junk.avi: cannot be"):
        VideoFrames([junk])
    with pytest.raises(FileNotFoundError, match="nofolder: image folder not found"):
        ImageFolderFrames([tmp_path / "nofolder"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty: no .png"):
        ImageFolderFrames([tmp_path / "empty"])
    with pytest.raises(ValueError, match="a mix"):
        open_frames([tmp_path / "empty", junk])
    video = write_video(tmp_path / "v.avi", [1, 2])
    with pytest.raises(ValueError, match=r"v.avi: frame size \(H, W\) = \(48, 64\), but the camera's image_size"):
        VideoFrames([video], sizes=[(480, 640)])
    with pytest.raises(FileNotFoundError, match="nothere.avi"):
        Capture.from_files(calibration=tmp_path / "c.json", videos=[tmp_path / "nothere.avi"])


def test_image_folders_natural_order_and_unequal_length(tmp_path: Path) -> None:
    for cam, count in (("a", 3), ("b", 12)):
        (tmp_path / cam).mkdir()
        for k in range(count):
            cv2.imwrite(str(tmp_path / cam / f"frame_{k}.png"), np.full((8, 10, 3), 20 * k, np.uint8))
    with pytest.warns(UserWarning, match=r"using the 3 that every folder has.*a lacks frame_3, frame_4, frame_5 "):
        src = ImageFolderFrames([tmp_path / "a", tmp_path / "b"])
    assert len(src) == 3
    # Found in review: one image missing in the middle shifted that camera by a frame from there on.
    (tmp_path / "b" / "frame_1.png").unlink()
    with pytest.warns(UserWarning, match="b lacks frame_1"):
        src = ImageFolderFrames([tmp_path / "a", tmp_path / "b"])
    assert len(src) == 2 and grey_levels(src.read([0, 1])).tolist() == [[0.0, 0.0], [40.0, 40.0]]
    (tmp_path / "d").mkdir()
    cv2.imwrite(str(tmp_path / "d" / "other.png"), np.zeros((8, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="d name their images without frame numbers"):
        ImageFolderFrames([tmp_path / "a", tmp_path / "d"])
    (tmp_path / "e").mkdir()
    cv2.imwrite(str(tmp_path / "e" / "frame_7.png"), np.zeros((8, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="no frame number is in every folder"):
        ImageFolderFrames([tmp_path / "a", tmp_path / "e"])
    (tmp_path / "c").mkdir()
    for k in (2, 10, 1):
        cv2.imwrite(str(tmp_path / "c" / f"frame_{k}.png"), np.full((8, 10, 3), k, np.uint8))
    src = ImageFolderFrames([tmp_path / "c"])
    assert grey_levels(src.read([0, 1, 2]))[:, 0].tolist() == [1.0, 2.0, 10.0]  # 2 before 10


# ------------------------------------------------------------------------------------------- from_files, joints
def test_from_files_with_joints(tmp_path: Path) -> None:
    rig = make_rig(("left", "right")).select([0, 1])
    rig = type(rig)(rig.K, rig.dist, rig.R, rig.t, torch.tensor([48, 64]), rig.names)
    calib = write_calibration(tmp_path / "c.json", rig)
    videos = [write_video(tmp_path / f"{n}.avi", [10, 20, 30]) for n in rig.names]
    pos = torch.arange(3 * 2 * 3, dtype=torch.float64).reshape(3, 2, 3)
    write_joints(tmp_path / "j.npz", ["neck", "pelvis"], pos, fps=30.0)
    cap = Capture.from_files(calibration=calib, videos=videos, joints=tmp_path / "j.npz")
    assert torch.equal(cap.joints, pos) and cap.joint_names == ("neck", "pelvis") and cap.fps == 30.0
    assert Capture.from_files(calibration=calib, videos=videos, fps=12.5).fps == 12.5
    write_joints(tmp_path / "short.npz", ["neck", "pelvis"], pos[:2])
    with pytest.raises(ValueError, match=r"short.npz: positions: expected 3 frames"):
        Capture.from_files(calibration=calib, videos=videos, joints=tmp_path / "short.npz")
    with pytest.raises(ValueError, match=r"videos: expected 2 videos"):
        Capture.from_files(calibration=calib, videos=videos[:1])
    with pytest.raises(ValueError, match=r"backgrounds: expected 2"):
        Capture.from_files(calibration=calib, videos=videos, backgrounds=videos[:1])
    with pytest.raises(TypeError, match="videos: expected a list"):
        Capture.from_files(calibration=calib, videos=str(videos[0]))


def test_joints_file_errors(tmp_path: Path) -> None:
    np.savez(tmp_path / "a.npz", positions=np.zeros((2, 1, 3)))
    with pytest.raises(ValueError, match="a.npz: missing field names"):
        read_joints(tmp_path / "a.npz")
    np.savez(tmp_path / "b.npz", names=np.array(["x"]), positions=np.zeros((2, 2, 3)))
    with pytest.raises(ValueError, match=r"b.npz: positions: expected \(T, J=1, 3\)"):
        read_joints(tmp_path / "b.npz")
    np.savez(tmp_path / "c.npz", names=np.array(["x"]), positions=np.full((2, 1, 3), np.inf))
    with pytest.raises(ValueError, match="c.npz: positions: expected finite"):
        read_joints(tmp_path / "c.npz")
    (tmp_path / "d.npz").write_bytes(b"truncated")
    with pytest.raises(ValueError, match="d.npz: not a readable"):
        read_joints(tmp_path / "d.npz")
    with pytest.raises(FileNotFoundError, match="e.npz"):
        read_joints(tmp_path / "e.npz")
    np.savez(tmp_path / "f.npz", names=np.array(["x"]), positions=np.zeros((2, 1, 3)), fps=np.array(-1.0))
    with pytest.raises(ValueError, match="f.npz: fps"):
        read_joints(tmp_path / "f.npz")


# ------------------------------------------------------------------------------------------- the Utrecht capture
def _utrecht(folder: str = "") -> Capture:
    root = data_path("utrecht")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # cam4/cam3 quirks, tested in test_utrecht_frame_count
        return Capture.from_files(calibration=[root / folder / c / "config.xml" for c in UTRECHT_CAMS],
                                  videos=[root / c / "video.avi" for c in UTRECHT_CAMS],
                                  backgrounds=[root / c / "background.avi" for c in UTRECHT_CAMS], units="mm")


def test_utrecht_from_files() -> None:
    cap = _utrecht()
    assert cap.rig.num_views == 4 and cap.rig.names == UTRECHT_CAMS
    assert cap.rig.sizes == ((486, 644),) * 4 and cap.fps == 50.0
    # The AVI headers say 428 frames; OpenCV/FFmpeg decodes 426 per camera (slot 0 and two 1-byte dropped
    # slots are not decodable); matched by timestamp, 426 frames are common to all four cameras.
    assert len(cap) == 426
    frames = cap.frames([0, 425])
    assert frames.shape == (2, 4, 3, 486, 644) and frames.dtype == torch.uint8
    assert frames.float().mean() > 20  # real images, not padding
    bg = cap.background(max_frames=3)
    assert bg.shape == (3, 4, 3, 486, 644) and cap.num_background_frames == 132
    assert (cap.rig.centers[:, 2] < 0).all()  # floor is z = 0 and up is -z (data README): cameras above it
    alt = _utrecht("alt_calibration")
    assert len(alt) == 426 and alt.rig.sizes == cap.rig.sizes


def test_utrecht_frame_count_and_sync_warnings() -> None:
    root = data_path("utrecht")
    with pytest.warns(UserWarning) as record:
        src = VideoFrames([root / c / "video.avi" for c in UTRECHT_CAMS])
    messages = " ".join(str(w.message) for w in record)
    assert "cam4/video.avi (+1 at the start" in messages  # cam4 decodes one slot earlier than the others
    assert "cam4/video.avi (1)" in messages  # and has a dropped frame (slot 16), repeated
    assert src.frame_counts == [426, 426, 426, 426] and len(src) == 426
    assert src.decoded[3, :15].tolist() == [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 13, 14]


def test_utrecht_seek_matches_sequential_decode() -> None:
    """OpenCV's seek lands one frame early in cam4/video.avi from frame 318 on; reads are verified."""
    path = data_path("utrecht", "cam4", "video.avi")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        src = VideoFrames([path])
    want = {}
    cv = cv2.VideoCapture(str(path))
    for d in range(322):
        ok, frame = cv.read()
        if d >= 318:
            want[d] = torch.from_numpy(frame[..., ::-1].copy()).permute(2, 0, 1)
    decoded = src.decoded[0].tolist()  # capture frame -> decoded frame (one repeated slot shifts them by 1)
    order = [decoded.index(321), decoded.index(318)]  # backwards: both seek
    got = src.read(order)
    assert torch.equal(got[0, 0], want[321]) and torch.equal(got[1, 0], want[318])


def test_utrecht_open_folder() -> None:
    root = data_path("utrecht")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cap = Capture.open(root)  # camN/{config.xml, video.avi, background.avi}, units mm
    assert cap.rig.names == UTRECHT_CAMS and len(cap) == 426 and cap.has_background
    assert_rig_equal(cap.rig, _utrecht().rig)


# ------------------------------------------------------------------------------------------- found in review
def test_frame_indices_are_ints_only() -> None:
    cap = synthetic_capture(frames=5, background=0, joints=False)
    assert torch.equal(cap.frames(np.int64(3)), cap.frames(3))
    assert torch.equal(cap.frames(torch.tensor(2)), cap.frames(2))
    assert torch.equal(cap.frames(np.arange(1, 3)), cap.frames([1, 2])) and cap.frames(range(4)).shape[0] == 4
    for bad in ("12", [1.7], torch.tensor([False, True, True]), [True], 2.0, np.array([0.5]), None):
        with pytest.raises(TypeError, match="index"):  # '12' had read frames 1 and 2; 1.7 had read frame 1
            cap.frames(bad)


def test_save_chunk_and_from_tensors_shapes(tmp_path: Path) -> None:
    cap = synthetic_capture(frames=2, background=0, joints=False)
    for chunk in (0, -1, True):
        with pytest.raises(ValueError, match="chunk"):  # -1 had written empty frame folders
            cap.save(tmp_path / "out", chunk=chunk)
    assert not (tmp_path / "out").exists()
    rig = make_rig()
    h, w = rig.max_image_size
    with pytest.raises(ValueError, match="frames"):  # 2 views for a 3-camera rig
        Capture.from_tensors(rig, torch.zeros(1, 2, 3, h, w, dtype=torch.uint8))
    with pytest.raises(ValueError, match="background"):
        Capture.from_tensors(rig, torch.zeros(1, 3, 3, h, w, dtype=torch.uint8),
                             background=torch.zeros(1, 3, 3, h, w - 1, dtype=torch.uint8))


def test_camera_names_cannot_escape_a_saved_capture() -> None:
    rig = make_rig()
    for bad in ("../../escape", "a/b", "..", ""):
        with pytest.raises(ValueError, match="names"):
            type(rig)(rig.K, rig.dist, rig.R, rig.t, rig.image_size, ("cam0", "cam1", bad))


def test_per_camera_folder_without_config_and_partial_backgrounds(tmp_path: Path) -> None:
    import shutil

    xml = data_path("utrecht") / "cam1" / "config.xml"  # 486 x 644
    for name in ("c0", "c1"):
        (tmp_path / name).mkdir()
        write_video(tmp_path / name / "video.avi", [10, 20, 30], size=(486, 644))
        shutil.copy(xml, tmp_path / name / "config.xml")
    write_video(tmp_path / "c0" / "background.avi", [5, 5, 5], size=(486, 644))
    with pytest.warns(UserWarning, match=r"cameras \['c1'\] have no background"):
        assert not Capture.open(tmp_path).has_background
    (tmp_path / "c1" / "config.xml").unlink()
    with pytest.raises(FileNotFoundError, match="c1/config.xml"):  # had opened a 1-camera capture silently
        Capture.open(tmp_path)


def test_corrupt_opencv_xml_is_a_value_error(tmp_path: Path) -> None:
    from limbtorch.io.calibration import read_filestorage

    for text in ("", "<?xml version=\"1.0\"?>\n<opencv_storage>\n<Camera", "garbage"):
        (tmp_path / "config.xml").write_text(text)
        with pytest.raises(ValueError, match="config.xml"):  # cv2 5 raised SystemError, not cv2.error
            read_filestorage(tmp_path / "config.xml")


def test_write_joints_is_atomic_and_checked(tmp_path: Path) -> None:
    # Found in review: a failed write left a truncated file over a good one; read rejected what write accepted.
    path = tmp_path / "j.npz"
    write_joints(path, ["neck", "pelvis"], torch.zeros(2, 2, 3), fps=25.0)
    good = path.read_bytes()
    for kwargs, error in (({"names": "ab"}, TypeError), ({"names": ["a", "a"]}, ValueError),
                          ({"fps": -5.0}, ValueError), ({"fps": math.nan}, ValueError),
                          ({"positions": torch.full((2, 2, 3), math.inf)}, ValueError),
                          ({"positions": np.array([[[1, 2, None]] * 2], dtype=object)}, TypeError)):
        args = {"names": ["neck", "pelvis"], "positions": torch.zeros(2, 2, 3), "fps": 25.0, **kwargs}
        with pytest.raises(error):
            write_joints(path, args["names"], args["positions"], args["fps"])
        assert path.read_bytes() == good
    assert [p.name for p in tmp_path.iterdir()] == ["j.npz"]  # no temporary left
    np.savez(tmp_path / "b.npz", names=np.array([b"neck", b"nose"]), positions=np.zeros((1, 2, 3)))
    assert read_joints(tmp_path / "b.npz")[0] == ("neck", "nose")  # had read "b'neck'"


def test_read_joints_refuses_non_numeric_fps_and_npy_files(tmp_path: Path) -> None:
    for fps in (np.array("25"), np.array(25 + 1j), np.array(True)):
        np.savez(tmp_path / "j.npz", names=np.array(["neck"]), positions=np.zeros((1, 1, 3)), fps=fps)
        with pytest.raises(ValueError, match="fps"):  # raw ufunc TypeErrors, and True read as 1 Hz
            read_joints(tmp_path / "j.npz")
    np.save(tmp_path / "j.npy", np.zeros((1, 1, 3)))
    with pytest.raises(ValueError, match="j.npy"):
        read_joints(tmp_path / "j.npy")


# ------------------------------------------------------------------------------------------- folder reader property
_OPS = st.sampled_from(["keep", "keep", "keep", "delete", "corrupt", "rename"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(views=st.integers(1, 3), count=st.integers(1, 7), data=st.data())
def test_every_frame_read_from_a_folder_names_the_file_it_came_from(tmp_path_factory, views, count, data) -> None:
    # Issue 18: missing, extra, corrupt and renamed frame files. Every image encodes the frame number its file
    # name states; whatever was done to the folders, each frame returned carries that number (or reading it is a
    # ValueError naming the file), and no frame is shifted onto another's number.
    root = tmp_path_factory.mktemp("folders")
    folders = []
    for v in range(views):
        folder = root / f"cam{v}"
        folder.mkdir()
        for k in range(count):
            op = data.draw(_OPS, label=f"cam{v} frame {k}")
            if op == "delete":
                continue
            number = k + 100 if op == "rename" else k  # renamed: the file now names (and holds) frame k + 100
            path = folder / f"{number:06d}.png"
            cv2.imwrite(str(path), np.full((4, 6, 3), number, np.uint8))
            if op == "corrupt":
                path.write_bytes(path.read_bytes()[:20])  # truncated
        if data.draw(st.booleans(), label=f"cam{v} extras"):
            (folder / "notes.txt").write_text("not an image")
            (folder / "000003.png.bak").write_bytes(b"backup")
        folders.append(folder)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            source = ImageFolderFrames(folders)
    except ValueError as err:  # nothing in common, an unreadable first image, no image at all: said clearly
        assert any(s in str(err) for s in ("in every folder", "cannot be read", "no .png")), err
        return
    assert len(source.numbers) == len(source) == len(set(source.numbers))
    for v, files in enumerate(source.files):
        for i, path in enumerate(files):
            assert int(path.stem) == source.numbers[i] and path.parent == folders[v]
    for i, number in enumerate(source.numbers):
        try:
            frame = source.read([i])
        except ValueError as err:
            assert ".png: cannot be read as an image" in str(err)
            continue
        assert (frame[0, :, :, :4, :6] == number).all(), (number, frame[0, :, 0, 0, 0])


def test_joints_rows_follow_frame_numbers_only_for_folders_numbered_from_zero(tmp_path: Path) -> None:
    # Found in review: folders numbered from 1 with a missing image had shifted every joint by a frame.
    cap = synthetic_capture(frames=4, background=0)
    cap.save(tmp_path / "cap")
    for start, gone, ok in ((0, 2, True), (1, 4, False)):  # numbered from 0 with a gap; from 1 lacking the last
        work = tmp_path / f"from{start}"
        shutil.copytree(tmp_path / "cap", work)
        for cam in cap.rig.names:
            for k in reversed(range(4)):
                (work / "frames" / cam / f"{k:06d}.png").rename(work / "frames" / cam / f"{k + start:06d}.png")
        (work / "frames" / cap.rig.names[0] / f"{gone:06d}.png").unlink()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if ok:
                opened = Capture.open(work)
                want = cap.joints[[0, 1, 3]].to(opened.joints)
                assert opened.frame_numbers == [0, 1, 3]
                assert torch.allclose(opened.joints, want, atol=1e-6, equal_nan=True)
            else:
                with pytest.raises(ValueError, match="positions: expected 3 frames"):
                    Capture.open(work)


# --------------------------------------------------------------------------------- other tools' session folders
def _session_rig(names: tuple[str, ...]) -> CameraRig:
    rig = make_rig(names)
    return CameraRig(rig.K, rig.dist[:, :5], rig.R, rig.t, torch.tensor([[48, 64], [32, 40], [48, 64]]), names)


def test_pose2sim_trial_opens_with_the_session_calibration(tmp_path: Path) -> None:
    """Pose2Sim: session/calibration/Calib_scene.toml, session/P1/T1/videos/cam01.mp4 ... (cameras "cam_01" ...),
    videos matched by camera number, not by file order."""
    rig = _session_rig(("cam_02", "cam_01", "cam_10"))
    (tmp_path / "calibration").mkdir()
    lt.io.write_camera_toml(tmp_path / "calibration" / "Calib_scene.toml", rig)
    trial = tmp_path / "P1" / "T1"
    (trial / "videos").mkdir(parents=True)
    for name, level, size in (("cam01", 20, (32, 40)), ("cam2", 120, (48, 64)), ("cam10", 220, (48, 64))):
        write_video(trial / "videos" / f"{name}.avi", [level] * 3, size)
    cap = Capture.open(trial)
    assert cap.rig.names == rig.names and cap.rig.sizes == rig.sizes and len(cap) == 3
    assert not cap.has_background
    torch.testing.assert_close(grey_levels(cap.frames(0)), torch.tensor([[120.0, 20, 220]]), atol=3, rtol=0)
    (trial / "videos" / "cam10.avi").unlink()
    with pytest.raises(ValueError, match="camera 'cam_10' has no video"):
        Capture.open(trial)


def test_anipose_session_opens_one_trial(tmp_path: Path) -> None:
    """anipose: session/calibration/calibration.toml with cameras "A", "B", "C" and videos-raw/<trial>-cam<X>."""
    rig = _session_rig(("A", "B", "C"))
    (tmp_path / "calibration").mkdir()
    lt.io.write_camera_toml(tmp_path / "calibration" / "calibration.toml", rig)
    (tmp_path / "videos-raw").mkdir()
    sizes = dict(zip("ABC", rig.sizes, strict=True))
    for trial, base in (("vid1", 10), ("vid2", 100)):
        for k, cam in enumerate("CAB"):
            write_video(tmp_path / "videos-raw" / f"{trial}-cam{cam}.avi", [base + 40 * k] * 2, sizes[cam])
    with pytest.raises(ValueError, match=r"trials \['vid1', 'vid2'\]; pass trial="):
        Capture.open(tmp_path)
    cap = Capture.open(tmp_path, trial="vid2")
    assert cap.rig.names == ("A", "B", "C") and len(cap) == 2
    torch.testing.assert_close(grey_levels(cap.frames(1)), torch.tensor([[140.0, 180, 100]]), atol=3, rtol=0)
    with pytest.raises(ValueError, match="no trial 'vid3'"):
        Capture.open(tmp_path, trial="vid3")
    (tmp_path / "calibration" / "calibration.toml").unlink()
    with pytest.raises(FileNotFoundError, match="needs calibration.toml"):
        Capture.open(tmp_path)
