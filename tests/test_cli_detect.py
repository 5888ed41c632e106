"""The detector's CLI: fit -> propose (resumable, atomic) -> evaluate on a tiny capture folder; frame ranges."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import limbtorch as lt
from limbtorch import _cli_detect
from limbtorch.cli import main


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    cap = lt.synthetic.make_capture(frames=24, views=4, size=(72, 96), seed=2, background_frames=6)
    path = tmp_path_factory.mktemp("cli") / "capture"
    cap.save(path)
    return path


@pytest.fixture(scope="module")
def model(folder, tmp_path_factory):
    cap = lt.Capture.open(folder)
    config = lt.DetectorConfig(n_rays=300, max_candidates=64, top_k=4, crop_size_px=(6, 6), background_per_frame=4,
                               background_fit_frames=6)
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    lt.Detector.fit(cap, range(20), config, progress=False).save(path)
    return path


def test_fit_command_writes_a_model(folder, tmp_path):
    out = tmp_path / "m.safetensors"
    assert main(["fit", str(folder), "-o", str(out), "--frames", "0:6"]) == 0
    assert lt.Detector.load(out).limbs == lt.body.PAPER_LIMB_NAMES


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

    monkeypatch.setattr(_cli_detect, "_CHUNK_FRAMES", 3)
    monkeypatch.setattr(det, "propose", flaky)
    cap = lt.Capture.open(folder)
    with pytest.raises(KeyboardInterrupt):
        _cli_detect.propose_to_file(det, cap, list(range(8)), out, model_id="m", progress=False)
    assert not out.exists() and len(list((tmp_path / "props.npz.parts").iterdir())) == 1
    _cli_detect.propose_to_file(det, cap, list(range(8)), out, model_id="m", progress=False)
    assert calls["n"] == 4, "the finished chunk was not proposed again"
    data = np.load(out)
    assert data["position"].shape == (8, 7, 4, 3) and data["frames"].tolist() == list(range(8))
    assert not (tmp_path / "props.npz.parts").exists()
    # the search draws per call, so the reference proposes the same chunks (frames 0-2, 3-5, 6-7)
    chunks = [real(cap.frames(list(range(i, min(i + 3, 8))))).log_ratio.numpy() for i in (0, 3, 6)]
    np.testing.assert_array_equal(data["log_ratio"], np.concatenate(chunks))


def test_propose_and_evaluate_commands(folder, model, tmp_path, capsys):
    out = tmp_path / "p.npz"
    assert main(["propose", str(model), str(folder), "-o", str(out), "--frames", "20:24"]) == 0
    assert np.load(out)["valid"].shape == (4, 7, 4)
    assert main(["evaluate", str(model), str(folder), "--frames", "20:24"]) == 0
    assert "| head |" in capsys.readouterr().out


def test_parse_frames_and_errors():
    assert _cli_detect.parse_frames(None, 4) == [0, 1, 2, 3]
    assert _cli_detect.parse_frames("1:7:2", 10) == [1, 3, 5]
    assert _cli_detect.parse_frames("2,5", 10) == [2, 5]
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
    assert main(["evaluate", str(model), str(tmp_path / "permuted"), "--frames", "20:24"]) == 1
    assert "cameras differ" in capsys.readouterr().err
    (tmp_path / "exists").mkdir()
    assert main(["synth", str(tmp_path / "exists")]) == 1
    assert "error" in capsys.readouterr().err
