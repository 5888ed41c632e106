"""The detector's CLI: fit -> propose (resumable, atomic) -> evaluate on a tiny capture folder; frame ranges."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import limbtorch as lt
from limbtorch import _cli_detect
from limbtorch.cli import main


def test_fit_command_writes_a_model(folder, tmp_path):
    out = tmp_path / "m.safetensors"
    assert main(["fit", str(folder), "-o", str(out), "--frames", "0:6"]) == 0
    assert lt.Detector.load(out).limbs == lt.body.PAPER_LIMB_NAMES


def test_propose_on_other_cameras_moves_a_view_relative_model(model, tmp_path, capsys):
    # Issue 15 item 3: a capture of 3 other cameras (other ring, sizes): the default (view-relative) model proposes
    # there, with a silhouette model fitted on that capture's background frames; a composite model refuses.
    other = tmp_path / "three"
    lt.synthetic.make_capture(frames=6, views=3, size=(64, 80), seed=2, background_frames=6, radius_m=1.2).save(other)
    out = tmp_path / "p.npz"
    assert main(["propose", str(model), str(other), "-o", str(out)]) == 0
    data = np.load(out)
    assert data["valid"].shape[:2] == (6, 7) and data["valid"][:, 0].any()
    composite = tmp_path / "composite.safetensors"
    lt.Detector.load(model).with_config(appearance="composite").save(composite)
    assert main(["propose", str(composite), str(other), "-o", str(tmp_path / "c.npz")]) == 1
    assert "appearance='composite'" in capsys.readouterr().err and not (tmp_path / "c.npz").exists()


def test_fit_command_pools_several_captures(folder, tmp_path):
    out = tmp_path / "m.safetensors"
    assert main(["fit", str(folder), str(folder), "-o", str(out), "--frames", "0:4"]) == 0
    frames = lt.Detector.load(out).models.poses[0].frame.tolist()
    assert sorted(frames) == [0, 1, 2, 3, 24, 25, 26, 27]  # the second folder's frames after the first's 24


def test_propose_resumes_and_never_leaves_a_partial_file(folder, model, tmp_path, monkeypatch):
    out = tmp_path / "props.npz"
    det = lt.Detector.load(model)
    real = det.propose
    calls = {"n": 0}

    def flaky(frames, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # interrupted during the second chunk
        return real(frames, *args, **kwargs)

    monkeypatch.setattr(det, "propose", flaky)
    cap = lt.Capture.open(folder)
    with pytest.raises(KeyboardInterrupt):
        _cli_detect.propose_to_file(det, cap, list(range(8)), out, model_id="m", progress=False, chunk_frames=3)
    assert not out.exists() and len(list((tmp_path / "props.npz.parts").iterdir())) == 1
    _cli_detect.propose_to_file(det, cap, list(range(8)), out, model_id="m", progress=False, chunk_frames=3)
    assert calls["n"] == 4, "the finished chunk was not proposed again"
    data = np.load(out)
    assert data["position"].shape == (8, 7, 4, 3) and data["frames"].tolist() == list(range(8))
    assert not (tmp_path / "props.npz.parts").exists()
    # each frame draws from its own stream: the resumed chunks equal one call over all eight frames
    np.testing.assert_array_equal(data["log_ratio"], real(cap.frames(list(range(8)))).log_ratio.numpy())


def test_propose_and_evaluate_commands(folder, model, tmp_path, capsys):
    out = tmp_path / "p.npz"
    assert main(["propose", str(model), str(folder), "-o", str(out), "--frames", "20:24"]) == 0
    assert np.load(out)["valid"].shape == (4, 7, 4)
    assert main(["evaluate", str(model), str(folder), "--frames", "20:24"]) == 0
    assert "| head |" in capsys.readouterr().out


def test_proposals_record_lengths_and_rate_and_export_to_trc(folder, model, tmp_path):
    out = tmp_path / "p.npz"
    assert main(["propose", str(model), str(folder), "-o", str(out), "--frames", "20:24"]) == 0
    data = np.load(out)
    det = lt.Detector.load(model)
    np.testing.assert_allclose(data["limb_length_m"], det.limb_lengths.double().numpy())
    assert float(data["fps"]) == lt.Capture.open(folder).fps
    assert main(["export", str(out), "-o", str(tmp_path / "p.trc")]) == 0
    rows = (tmp_path / "p.trc").read_text().splitlines()[5:]
    assert [int(r.split("\t")[0]) for r in rows] == [21, 22, 23, 24]  # Frame# = frame number + 1


def test_a_deleted_image_keeps_every_frame_its_number(folder, model, tmp_path):
    # Issue 18 item 1: without joints, deleting cam2/000007.png had relabelled frames 8-19 as 7-18.
    broken = tmp_path / "capture"
    shutil.copytree(folder, broken)
    (broken / "joints.npz").unlink()
    (broken / "frames" / lt.Capture.open(folder).rig.names[2] / "000007.png").unlink()
    with pytest.warns(UserWarning, match="000007"):
        cap = lt.Capture.open(broken)
    assert len(cap) == 23 and cap.frame_numbers == [*range(7), *range(8, 24)]
    assert torch.equal(cap.frames([7]), lt.Capture.open(folder).frames([8]))  # position 7 is frame 8
    out = tmp_path / "p.npz"
    with pytest.warns(UserWarning, match="no frame 7"), warnings.catch_warnings():
        warnings.filterwarnings("ignore", "image folders hold different frames")
        assert main(["propose", str(model), str(broken), "-o", str(out), "--frames", "5:10"]) == 0
    data = np.load(out)
    assert data["frames"].tolist() == [5, 6, 8, 9]
    whole = lt.Detector.load(model).propose(lt.Capture.open(folder).frames([5, 6, 8, 9]))
    np.testing.assert_array_equal(data["position"], whole.position.numpy())
    # With joints, the rows of the frames present are used (joints.npz keeps a row for every frame number).
    shutil.copy(folder / "joints.npz", broken / "joints.npz")
    with pytest.warns(UserWarning):
        cap = lt.Capture.open(broken)
    assert torch.equal(cap.joints[7], lt.Capture.open(folder).joints[8])


def test_parse_frames_and_errors():
    assert _cli_detect.parse_frames(None, 4) == [0, 1, 2, 3]
    assert _cli_detect.parse_frames("1:7:2", 10) == [1, 3, 5]
    assert _cli_detect.parse_frames("2,5", 10) == [2, 5]
    with pytest.warns(UserWarning, match="no frame 6, 7, 8"):
        assert _cli_detect.parse_frames("4:", [2, 4, 5, 9]) == [1, 2, 3]  # positions of frames 4, 5 and 9
    with pytest.warns(UserWarning, match="no frame 3"):
        assert _cli_detect.parse_frames("2,3,9", [2, 4, 5, 9]) == [0, 3]
    with pytest.raises(ValueError, match="out of range"):
        _cli_detect.parse_frames("10", [2, 4, 5, 9])
    with pytest.raises(ValueError, match="--frames"):
        _cli_detect.parse_frames("a:b", 10)
    with pytest.raises(ValueError, match="--frames"):
        _cli_detect.parse_frames("3,12", 10)
    assert main(["evaluate", "/nonexistent/model.safetensors", "/nonexistent"]) == 1
    assert torch.__version__


def test_review_findings_clear_errors_before_any_work(folder, model, tmp_path, capsys):
    # Found in review: tracebacks for folders given as output files, empty frame ranges, other cameras.
    (tmp_path / "dir.npz").mkdir()
    assert main(["propose", str(model), str(folder), "-o", str(tmp_path / "dir.npz")]) == 1
    assert "is a folder" in capsys.readouterr().err
    assert main(["fit", str(folder), "-o", str(tmp_path), "--frames", "0:6"]) == 1
    for frames in ("5:2", "100:200", "0:6:0"):
        assert main(["propose", str(model), str(folder), "-o", str(tmp_path / "p.npz"), "--frames", frames]) == 1
        assert "--frames" in capsys.readouterr().err
    assert not any(p.name.endswith(".parts") for p in tmp_path.iterdir())  # nothing left behind
    cap = lt.Capture.open(folder)
    order = [3, 2, 1, 0]
    other = lt.Capture.from_tensors(cap.rig.select(order), cap.frames(range(len(cap)))[:, order],
                                    background=cap.background()[:, order], joints=cap.joints,
                                    joint_names=cap.joint_names)
    other.save(tmp_path / "permuted")
    # other cameras (here the same ones permuted): a view-relative model moves to them, a composite one refuses
    assert main(["evaluate", str(model), str(tmp_path / "permuted"), "--frames", "20:24"]) == 0
    capsys.readouterr()
    composite = tmp_path / "composite.safetensors"
    lt.Detector.load(model).with_config(appearance="composite").save(composite)
    assert main(["evaluate", str(composite), str(tmp_path / "permuted"), "--frames", "20:24"]) == 1
    assert "cameras differ" in capsys.readouterr().err
    (tmp_path / "exists").mkdir()
    assert main(["synth", str(tmp_path / "exists")]) == 1
    assert "error" in capsys.readouterr().err


def test_a_changed_capture_is_never_resumed_from_stale_chunks(folder, model, tmp_path, monkeypatch):
    # Issue 18 item 3: after a failed run, frames 0-9 replaced by the empty room came back with the old proposals.
    work = tmp_path / "capture"
    shutil.copytree(folder, work)
    out = tmp_path / "p.npz"
    calls = {"n": 0}
    real = lt.Detector.propose

    def failing_second_chunk(self, frames, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise ValueError("disk full")
        return real(self, frames, *args, **kwargs)

    monkeypatch.setattr(lt.Detector, "propose", failing_second_chunk)
    assert main(["propose", str(model), str(work), "-o", str(out), "--frames", "0:20"]) == 1
    assert len(list((tmp_path / "p.npz.parts").iterdir())) == 1  # frames 0-9 kept
    monkeypatch.setattr(lt.Detector, "propose", real)
    cap = lt.Capture.open(work)
    for cam in cap.rig.names:  # frames 0-9 of every camera become the empty background
        for i in range(10):
            shutil.copy(work / "background" / cam / "000000.png", work / "frames" / cam / f"{i:06d}.png")
    assert main(["propose", str(model), str(work), "-o", str(out), "--frames", "0:20"]) == 0
    fresh = tmp_path / "fresh.npz"
    assert main(["propose", str(model), str(work), "-o", str(fresh), "--frames", "0:20"]) == 0
    np.testing.assert_array_equal(np.load(out)["valid"], np.load(fresh)["valid"])
    assert not np.load(out)["valid"][:10].any()


def test_outputs_never_replace_inputs_and_get_ordinary_permissions(folder, model, tmp_path, capsys):
    # Issue 18 items 4 and 5: -o naming the model or a file of the capture had replaced it; files were 0600.
    work = tmp_path / "capture"
    shutil.copytree(folder, work)
    copy = tmp_path / "m.safetensors"
    shutil.copy(model, copy)
    before = copy.read_bytes()
    assert main(["propose", str(copy), str(work), "-o", str(copy)]) == 1
    assert "is the input" in capsys.readouterr().err and copy.read_bytes() == before
    truth = (work / "joints.npz").read_bytes()
    assert main(["fit", str(work), "-o", str(work / "joints.npz")]) == 1
    assert main(["propose", str(copy), str(work), "-o", str(work / "p.npz")]) == 1
    assert "lies inside" in capsys.readouterr().err and (work / "joints.npz").read_bytes() == truth
    old = os.umask(0o022)
    try:
        out = tmp_path / "p.npz"
        assert main(["propose", str(copy), str(work), "-o", str(out), "--frames", "0:2"]) == 0
        lt.Detector.load(copy).save(tmp_path / "again.safetensors")
        saved = lt.Capture.open(work).save(tmp_path / "saved")
        for path in (out, tmp_path / "again.safetensors", saved / "calibration.json", saved / "joints.npz"):
            assert stat.S_IMODE(path.stat().st_mode) == 0o644, path
        assert stat.S_IMODE(saved.stat().st_mode) == 0o755
    finally:
        os.umask(old)


def test_small_faults_found_as_a_new_user(folder, model, tmp_path, capsys, monkeypatch):
    # Issue 18 item 7: a corrupt PNG gave a traceback; Ctrl-C a traceback; unused frame folders passed silently;
    # an unwritable -o was found only after fitting.
    work = tmp_path / "capture"
    shutil.copytree(folder, work)
    cam = lt.Capture.open(work).rig.names[1]
    (work / "frames" / cam / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n not an image")
    assert main(["propose", str(model), str(work), "-o", str(tmp_path / "p.npz"), "--frames", "0:5"]) == 1
    err = capsys.readouterr().err
    assert "000003.png: cannot be read as an image" in err and "Traceback" not in err
    shutil.copytree(work / "frames" / cam, work / "frames" / "extra_cam")
    with pytest.warns(UserWarning, match="frames/extra_cam belong to no camera"):
        lt.Capture.open(work)
    monkeypatch.setattr(lt.Detector, "propose", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    assert main(["propose", str(model), str(folder), "-o", str(tmp_path / "q.npz"), "--frames", "0:5"]) == 130
    assert "interrupted; 0 of 5 frames kept" in capsys.readouterr().err
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(_cli_detect.os, "access", lambda path, mode: real_access(path, mode) and Path(path) != locked)
    fitted = []
    monkeypatch.setattr(lt.Detector, "fit", lambda *a, **k: fitted.append(1))
    assert main(["fit", str(folder), "-o", str(locked / "m.safetensors")]) == 1  # a read-only folder (as if)
    assert "is not writable" in capsys.readouterr().err and not fitted  # refused before any fitting


def test_joints_in_millimetres_get_a_clear_error_under_a_memory_limit(folder, tmp_path):
    # Issue 18 item 2: millimetre joints had grown `fit` to ~24 GB (killed, rc 137, no message).
    work = tmp_path / "capture"
    shutil.copytree(folder, work)
    names, positions, fps = lt.io.read_joints(work / "joints.npz")
    lt.io.write_joints(work / "joints.npz", names, positions * 1000, fps)
    script = ("import resource, sys\n"
              "resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))\n"
              "from limbtorch.cli import main\n"
              f"sys.exit(main(['fit', {str(work)!r}, '-o', {str(tmp_path / 'm.safetensors')!r}]))\n")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert run.returncode == 1, run.stderr[-2000:]
    assert "look like millimetres" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "m.safetensors").exists()
