"""``limbtorch info``: a saved capture folder, the file-by-file form, the Utrecht folder, errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from limbtorch.cli import main
from tests.conftest import data_path
from tests.test_capture import synthetic_capture, write_video
from tests.test_io_calibration import make_rig


def test_info_on_saved_capture(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = synthetic_capture(frames=3, background=2).save(tmp_path / "cap")
    assert main(["info", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "cameras: 3" in out and "frames: 3 (25 fps, 0.12 s)" in out and "background frames: 2" in out
    assert "cam_10" in out and "240 x 320" in out and "486 x 644" in out
    assert "joints: 4 over 3 frames, 8.3% missing: head_top, neck, pelvis, left_knee" in out  # 1 of 12 NaN
    assert "-0.369" in out  # k1 = -0.37 + 1e-3 * U(0, 1) in make_rig


def test_info_file_by_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from limbtorch.io import write_calibration

    rig = make_rig()
    rig = type(rig)(rig.K, rig.dist, rig.R, rig.t, [48, 64], rig.names)
    calib = write_calibration(tmp_path / "c.json", rig)
    videos = [str(write_video(tmp_path / f"{n}.avi", [10, 20, 30, 40] if n == "side" else [1, 2, 3]))
              for n in rig.names]
    assert main(["info", "--calibration", str(calib), "--videos", *videos]) == 0
    captured = capsys.readouterr()
    assert "frames: 3 (25 fps" in captured.out and "background frames: none" in captured.out
    assert "warning: videos differ in length" in captured.err
    assert "side.avi (+0 at the start, +1 at the end)" in captured.err


def test_info_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(tmp_path / "nothere")]) == 1
    assert "capture folder not found" in capsys.readouterr().err
    assert main(["info"]) == 1
    assert "give a capture folder" in capsys.readouterr().err
    assert main(["info", str(tmp_path), "--calibration", "x.json"]) == 1
    assert main(["info", "--calibration", "x.json"]) == 1
    assert "--calibration needs --videos" in capsys.readouterr().err


def test_info_utrecht(capsys: pytest.CaptureFixture[str]) -> None:
    root = data_path("utrecht")
    assert main(["info", str(root)]) == 0
    out = capsys.readouterr().out
    assert "cameras: 4" in out and "frames: 426 (50 fps, 8.52 s)" in out and "background frames: 132" in out
    # cam1 centre from config.xml, metres (reported in the README's API tour)
    assert "cam1  486 x 644    490.76    493.26   334.69   222.40    3.485,   4.446,  -1.803   -0.3687" in out
