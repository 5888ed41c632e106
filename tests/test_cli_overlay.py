"""Pictures people look at: ``limbtorch overlay`` (a video of the proposals on every view) and ``limbtorch info
--preview`` (silhouettes and projected joints of one frame), on a small saved built-in capture."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch

import limbtorch as lt
from limbtorch.cli import main
from limbtorch.viz import draw_overlay, write_video

_H, _W = 72, 96  # the image size of the folder fixture (conftest)


def read_video(path) -> list[np.ndarray]:
    video = cv2.VideoCapture(str(path))
    assert video.isOpened()
    frames = []
    while True:
        ok, frame = video.read()
        if not ok:
            return frames
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))


def person_box(cap: lt.Capture, position: int, view: int, pad: int = 6) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1): the bounding box of the true joints in one view, ``pad`` pixels wider."""
    pixels, _, _ = cap.rig.project(cap.joints[position].to(cap.rig.dtype))  # (V, J, 2)
    u, v = pixels[view, :, 0], pixels[view, :, 1]
    return int(u.min()) - pad, int(v.min()) - pad, int(u.max()) + pad, int(v.max()) + pad


def test_overlay_video_decodes_and_draws_on_the_person(folder, model, tmp_path, capsys):
    out = tmp_path / "out.mp4"
    assert main(["overlay", str(model), str(folder), "-o", str(out), "--frames", "20:24"]) == 0
    assert "wrote" in capsys.readouterr().out and [p.name for p in tmp_path.iterdir()] == ["out.mp4"]
    frames = read_video(out)
    cap, det = lt.Capture.open(folder), lt.Detector.load(model)
    raw = cap.frames(range(20, 24))
    expected = draw_overlay(raw, cap.rig, det.propose(raw), 0, top=5, number=20)  # what was written, frame 20
    assert len(frames) == 4  # one per --frames frame
    assert frames[0].shape == expected.shape and expected.shape[:2] == (2 * _H + 132, 2 * _W)  # 2 x 2 views + strip
    # The drawing is where the person is: of the pixels the overlay changed in the views (camera names excluded),
    # almost all lie in the box of the true joints of their view, and every view has some.
    for b, image in enumerate(frames):
        for view in range(4):
            r, c = divmod(view, 2)
            tile = image[r * _H : (r + 1) * _H, c * _W : (c + 1) * _W].astype(np.int16)
            plain = raw[b, view].permute(1, 2, 0).numpy().astype(np.int16)
            changed = np.abs(tile - plain).max(-1) > 60  # mp4v changes pixels by less
            changed[:14, :40] = False  # the camera's name
            u0, v0, u1, v1 = person_box(cap, 20 + b, view)
            inside = changed[max(v0, 0) : v1, max(u0, 0) : u1].sum()
            assert changed.sum() > 20 and inside / changed.sum() > 0.9, (b, view, inside, changed.sum())


def test_overlay_with_panel_and_errors(folder, model, tmp_path, capsys):
    out = tmp_path / "panel.mp4"
    assert main(["overlay", str(model), str(folder), "-o", str(out), "--frames", "20:22", "--panel"]) == 0
    frames = read_video(out)
    height = 2 * _H + 132
    assert len(frames) == 2 and frames[0].shape == (height, 2 * _W + height, 3)  # a square 3D panel on the right
    assert main(["overlay", str(model), str(folder), "-o", str(tmp_path / "x.avi")]) == 1
    assert "expected a .mp4" in capsys.readouterr().err
    assert main(["overlay", str(model), str(folder), "-o", str(tmp_path / "y.mp4"), "--top", "0"]) == 1
    assert "--top" in capsys.readouterr().err
    assert main(["overlay", str(model), str(folder), "-o", str(folder / "y.mp4")]) == 1
    assert "lies inside" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["panel.mp4"]


def test_write_video_is_atomic_and_checks_its_input(tmp_path):
    image = np.zeros((33, 47, 3), np.uint8)  # odd sizes: padded to 34 x 48

    def interrupted():
        yield image
        yield image
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_video(tmp_path / "v.mp4", interrupted())
    assert not list(tmp_path.iterdir())  # nothing, not even the temporary file
    path, count = write_video(tmp_path / "v.mp4", [image] * 3, fps=10)
    assert count == 3 and read_video(path)[0].shape == (34, 48, 3)
    with pytest.raises(ValueError, match="every image must be"):
        write_video(tmp_path / "w.mp4", [image, image[:10]])
    with pytest.raises(ValueError, match="uint8"):
        write_video(tmp_path / "w.mp4", [image.astype(np.float32)])
    with pytest.raises(ValueError, match="at least one image"):
        write_video(tmp_path / "w.mp4", [])
    with pytest.raises(ValueError, match=".mp4"):
        write_video(tmp_path / "w.png", [image])
    with pytest.raises(ValueError, match="fps"):
        write_video(tmp_path / "w.mp4", [image], fps=0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]


_PH, _PW = 144, 192  # the preview capture's image size (the person about 10 x 40 px)


@pytest.fixture(scope="module")
def preview_folder(tmp_path_factory):
    cap = lt.synthetic.make_capture(frames=8, views=4, size=(_PH, _PW), seed=1, background_frames=6)
    return cap.save(tmp_path_factory.mktemp("preview") / "capture")


def joint_pixels_are_red(image: np.ndarray, cap: lt.Capture, position: int) -> float:
    """Share of (joint, view) pairs whose projected pixel in the mosaic is the joints' red (255, 40, 40)."""
    pixels, _, valid = cap.rig.project(cap.joints[position].to(cap.rig.dtype))  # (V, J, 2)
    hits, total = 0, 0
    for view in range(cap.rig.num_views):
        r, c = divmod(view, 2)
        for (u, v), ok in zip(pixels[view].round().long().tolist(), valid[view].tolist(), strict=True):
            if ok:
                total += 1
                hits += tuple(image[r * _PH + v, c * _PW + u]) == (255, 40, 40)
    return hits / total


def test_preview_draws_silhouettes_and_projected_joints(preview_folder, tmp_path, capsys):
    out = tmp_path / "preview.png"
    assert main(["info", str(preview_folder), "--preview", str(out), "--preview-frame", "5"]) == 0
    text = capsys.readouterr().out
    assert "silhouettes (blue) from 6 background frames" in text and "inside each image: cam0 16/16" in text
    image = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert image.shape == (2 * _PH, 2 * _PW, 3)
    cap = lt.Capture.open(preview_folder)
    assert joint_pixels_are_red(image, cap, 5) > 0.9  # the joints are drawn where they project
    # The silhouette (viz.draw_masks: tinted 60 % frame + 40 % (0, 160, 255), outlined in (0, 160, 255)) is on the
    # person in every view: 20 pixels or more (the rest of the person is under the bones and joints), nearly all in the
    # joints' box (a few specks of sensor noise outside).
    for view in range(4):
        r, c = divmod(view, 2)
        plain = cap.frames([5])[0, view].permute(1, 2, 0).numpy().astype(np.float32)
        tinted = 0.6 * plain + 0.4 * np.array([0, 160, 255], np.float32)
        tile = image[r * _PH : (r + 1) * _PH, c * _PW : (c + 1) * _PW].astype(np.float32)
        is_tinted = (np.abs(tile - tinted).max(-1) <= 1) | (tile == [0, 160, 255]).all(-1)
        u0, v0, u1, v1 = person_box(cap, 5, view, pad=3)
        inside = is_tinted[max(v0, 0) : v1, max(u0, 0) : u1]
        assert inside.sum() >= 20 and inside.sum() >= 0.8 * is_tinted.sum(), (view, inside.sum(), is_tinted.sum())


def test_preview_without_background_and_errors(preview_folder, tmp_path, capsys):
    work = tmp_path / "capture"
    shutil.copytree(preview_folder, work)
    shutil.rmtree(work / "background")
    out = tmp_path / "p.png"
    assert main(["info", str(work), "--preview", str(out)]) == 0
    assert "no background frames: drawn without silhouettes" in capsys.readouterr().out
    image = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert joint_pixels_are_red(image, lt.Capture.open(work), 0) > 0.9
    assert main(["info", str(work), "--preview", str(tmp_path / "q.png"), "--preview-frame", "99"]) == 1
    assert "no frame 99 (numbered 0-7)" in capsys.readouterr().err
    assert main(["info", str(work), "--preview", str(tmp_path / "q.jpg")]) == 1
    assert "expected a .png" in capsys.readouterr().err
    assert main(["info", str(work), "--preview-frame", "3"]) == 1
    assert "goes with --preview" in capsys.readouterr().err
    assert main(["info", str(work), "--preview", str(work / "q.png")]) == 1
    assert "lies inside" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture", "p.png"]
    assert torch.__version__
