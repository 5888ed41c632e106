"""Batch runs over captures (``limbtorch.runner``, ``limbtorch propose`` with several captures) and the Ray backend:
one file per capture, failures reported and skipped, files identical to the single-capture run's."""

from __future__ import annotations

import builtins
import hashlib
import shutil

import numpy as np
import pytest

import limbtorch as lt
from limbtorch.cli import main
from limbtorch.runner import content_key, output_paths, propose_captures

_FIELDS = ("position", "axis", "rotation", "log_ratio", "train_index", "valid", "frames", "limbs")


@pytest.fixture(scope="module")
def single(folder, model, tmp_path_factory):
    """Frames 2-8 of the capture through today's single-capture command."""
    out = tmp_path_factory.mktemp("single") / "p.npz"
    assert main(["propose", str(model), str(folder), "-o", str(out), "--frames", "2:9"]) == 0
    return np.load(out)


def assert_same_file(path, expected) -> None:
    data = np.load(path)
    assert sorted(data.files) == sorted(expected.files) and set(_FIELDS) <= set(data.files)
    for f in data.files:
        np.testing.assert_array_equal(data[f], expected[f], err_msg=f)


def test_three_captures_one_broken(folder, model, single, tmp_path, capsys):
    # Two captures that share a folder name (a/trial, b/trial) and one whose calibration is not JSON.
    for parent in ("a", "b", "c"):
        shutil.copytree(folder, tmp_path / parent / "trial")
    (tmp_path / "c" / "trial" / "calibration.json").write_text("{ not json")
    captures = [str(tmp_path / p / "trial") for p in ("a", "c", "b")]
    out = tmp_path / "out"
    rc = main(["propose", str(model), *captures, "-o", str(out), "--frames", "2:9"])
    cap = capsys.readouterr()
    assert rc == 1  # a capture failed
    assert sorted(p.name for p in out.iterdir()) == ["trial-3.npz", "trial.npz"]  # c's trial-2.npz never written
    failed = [line for line in cap.err.splitlines() if line.startswith("FAILED")]
    assert len(failed) == 1 and f"{tmp_path / 'c' / 'trial'}" in failed[0] and "calibration.json" in failed[0]
    assert "Traceback" not in cap.err
    assert "3 captures, 2 written, 14 frames in" in cap.out and "1 failed" in cap.out
    for name in ("trial.npz", "trial-3.npz"):  # the batch's files are the single-capture command's, bit for bit
        assert_same_file(out / name, single)


def test_python_function_and_resume(folder, model, single, tmp_path, monkeypatch):
    shutil.copytree(folder, tmp_path / "x")
    det = lt.Detector.load(model)
    real = lt.Detector.propose
    calls = {"n": 0}

    def failing_second_chunk(self, frames, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("out of memory")
        return real(self, frames, *args, **kwargs)

    monkeypatch.setattr(lt.Detector, "propose", failing_second_chunk)
    summary = propose_captures(det, [tmp_path / "x"], tmp_path / "out", frames=range(2, 9), chunk_frames=3,
                               progress=False)
    assert summary.failures[0].error == "out of memory" and not (tmp_path / "out" / "x.npz").exists()
    assert len(list((tmp_path / "out" / "x.npz.parts").iterdir())) == 1  # the first chunk is kept
    summary = propose_captures(det, [tmp_path / "x"], tmp_path / "out", frames=range(2, 9), chunk_frames=3,
                               progress=False)
    assert calls["n"] == 4  # resumed: chunks 2 and 3 only
    assert not summary.failures and summary.frames == 7 and "1 captures, 1 written, 7 frames" in summary.line()
    assert_same_file(tmp_path / "out" / "x.npz", single)
    # The single-capture command's key (the model file) and the batch's (its bytes hashed once) are one key, so
    # either resumes the other's chunks.
    data = model.read_bytes()
    assert content_key(model, folder) == content_key(data, folder) == content_key(hashlib.sha256(data), folder)


def test_bad_arguments_are_refused_before_any_work(folder, model, tmp_path, capsys):
    with pytest.raises(ValueError, match="given twice"):
        output_paths([folder, folder], tmp_path)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="out_dir: .* is a file"):
        output_paths([folder], tmp_path / "file")
    with pytest.raises(ValueError, match="outputs: expected one file per capture"):
        propose_captures(model, [folder], [tmp_path / "a.npz", tmp_path / "b.npz"], progress=False)
    with pytest.raises(ValueError, match="lies inside the capture"):
        propose_captures(model, [folder], folder, progress=False)
    with pytest.raises(TypeError, match="captures"):
        propose_captures(model, str(folder), tmp_path, progress=False)
    with pytest.raises(TypeError, match="frames"):
        propose_captures(model, [folder], tmp_path, frames=2.5, progress=False)
    with pytest.raises(ValueError, match="chunk_frames"):
        propose_captures(model, [folder], tmp_path, chunk_frames=0, progress=False)
    with pytest.raises(ValueError, match="workers"):
        propose_captures(model, [folder], tmp_path, workers=0, progress=False)
    with pytest.raises(TypeError, match="detector"):
        propose_captures(3, [folder], tmp_path, progress=False)
    assert main(["propose", str(model), str(folder), str(folder), "-o", str(tmp_path / "p.npz")]) == 1
    assert "-o is a folder" in capsys.readouterr().err
    assert main(["propose", str(model), str(folder), str(tmp_path / "none"), "-o", str(model)]) == 1
    assert "-o is a folder" in capsys.readouterr().err
    assert main(["propose", str(model), str(folder), str(tmp_path / "none"), "-o", str(folder / "out")]) == 1
    assert "lies inside" in capsys.readouterr().err and not (folder / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # nothing written


def test_a_clear_error_without_ray(folder, model, tmp_path, capsys, monkeypatch):
    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray" or name.startswith("ray."):
            raise ModuleNotFoundError("No module named 'ray'", name="ray")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    assert main(["propose", str(model), str(folder), "-o", str(tmp_path / "p.npz"), "--ray"]) == 1
    assert "pip install 'limbtorch[ray]'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_ray_two_workers_give_the_single_process_files(folder, model, single, tmp_path):
    ray = pytest.importorskip("ray", reason="Ray not installed (pip install 'limbtorch[ray]'); CI installs it")
    shutil.copytree(folder, tmp_path / "a")
    shutil.copytree(folder, tmp_path / "b")
    (tmp_path / "broken").mkdir()
    ray.init(num_cpus=2, include_dashboard=False)
    try:  # chunks of 3 frames over 2 workers: 3 chunks per capture, both captures' chunks interleaved
        summary = propose_captures(model, [tmp_path / "a", tmp_path / "broken", tmp_path / "b"], tmp_path / "out",
                                   frames="2:9", ray=True, chunk_frames=3, progress=False)
    finally:
        ray.shutdown()
    assert [r.error is None for r in summary.results] == [True, False, True]
    assert "broken" in summary.failures[0].error
    assert summary.frames == 14
    assert_same_file(tmp_path / "out" / "a.npz", single)
    assert_same_file(tmp_path / "out" / "b.npz", single)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.npz", "b.npz"]  # no .parts left


def test_ctrl_c_in_a_batch_keeps_what_was_finished(folder, model, tmp_path, capsys, monkeypatch):
    shutil.copytree(folder, tmp_path / "a")
    shutil.copytree(folder, tmp_path / "b")
    real = lt.Detector.propose
    calls = {"n": 0}

    def interrupted_in_b(self, frames, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:  # 7 frames are one chunk of 10: a's, then Ctrl-C in b's
            raise KeyboardInterrupt
        return real(self, frames, *args, **kwargs)

    monkeypatch.setattr(lt.Detector, "propose", interrupted_in_b)
    args = ["propose", str(model), str(tmp_path / "a"), str(tmp_path / "b"), "-o", str(tmp_path / "out"),
            "--frames", "2:9"]
    assert main(args) == 130
    err = capsys.readouterr().err
    assert "interrupted" in err and "rerun the same command to resume" in err and "Traceback" not in err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.npz", "b.npz.parts"]
    monkeypatch.setattr(lt.Detector, "propose", real)
    assert main(args) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.npz", "b.npz"]
