"""Shared fixtures: devices (cpu, plus cuda when available), dtypes, data paths, tolerance-aware assert_close, and a
small fitted detector (fitted once per session: the detector, scoring and model-file tests share it)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

import limbtorch as lt

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

# The suite is many small tensor ops: one intra-op thread is as fast on 2 cores and immune to oversubscription
# (with other processes busy, 2 OpenMP threads made small ops 100x slower here). Benchmarks set their own.
torch.set_num_threads(1)

_DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=_DEVICES)
def device(request: pytest.FixtureRequest) -> torch.device:
    """Every available device."""
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request: pytest.FixtureRequest) -> torch.dtype:
    """Both floating dtypes."""
    return request.param


def data_path(*parts: str) -> Path:
    """A path under ../shared/data, skipping the test with a reason when it is absent."""
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"development data not found at {path} (../shared/data beside the repository)")
    return path


def assert_close(actual: torch.Tensor, expected: torch.Tensor, *, rtol: float | None = None,
                 atol: float | None = None) -> None:
    """torch.testing.assert_close with tolerances picked by dtype (float32 looser than float64)."""
    if actual.dtype == torch.float64 and rtol is None and atol is None:
        rtol, atol = 1e-9, 1e-9
    elif rtol is None and atol is None:
        rtol, atol = 1e-4, 1e-4
    torch.testing.assert_close(actual, expected.to(actual), rtol=rtol, atol=atol)


SMALL_FRAMES, SMALL_TRAIN = 36, 30  # the small capture's frames; the detector is fitted on the first SMALL_TRAIN


@pytest.fixture(scope="session")
def capture() -> lt.synthetic.SyntheticCapture:
    """The built-in capture, small: 36 frames, 4 views of 96x128, 12 background frames."""
    return lt.synthetic.make_capture(frames=SMALL_FRAMES, views=4, size=(96, 128), seed=0, background_frames=12)


@pytest.fixture(scope="session")
def detector(capture: lt.synthetic.SyntheticCapture) -> lt.Detector:
    """A detector fitted on frames 0-29 of ``capture`` (small search and crops)."""
    config = lt.DetectorConfig(n_rays=600, max_candidates=256, top_k=8, crop_size_px=(8, 8), background_per_frame=6)
    return lt.Detector.fit(capture, range(SMALL_TRAIN), config, progress=False)


@pytest.fixture(scope="session")
def silhouette_detector(capture: lt.synthetic.SyntheticCapture, detector: lt.Detector) -> lt.Detector:
    """``detector``'s config with the crops' silhouette channel, fitted the same way."""
    config = replace(detector.config, silhouette_channel=True)
    return lt.Detector.fit(capture, range(SMALL_TRAIN), config, progress=False)



@pytest.fixture(scope="session")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The command-line tests' capture folder: 24 frames, 4 views of 72x96, 6 background frames (tests that change
    it work on a copy)."""
    cap = lt.synthetic.make_capture(frames=24, views=4, size=(72, 96), seed=2, background_frames=6)
    return cap.save(tmp_path_factory.mktemp("cli") / "capture")


@pytest.fixture(scope="session")
def model(folder: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model file fitted on frames 0-19 of ``folder`` (small search and crops)."""
    config = lt.DetectorConfig(n_rays=300, max_candidates=64, top_k=4, crop_size_px=(6, 6), background_per_frame=4,
                               background_fit_frames=6)
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    lt.Detector.fit(lt.Capture.open(folder), range(20), config, progress=False).save(path)
    return path
