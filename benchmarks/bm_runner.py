"""Batch runner throughput, CPU: ``propose`` over 3 capture folders of the built-in capture (4 views at 640 x 480,
20 frames each, PNG folders written once; frames 500-559 of subject 0, the detector fitted on frames 0-499 as the
accuracy benchmark's) through the single-capture command run once per capture (``limbtorch propose MODEL CAPTURE -o
FILE``, the reference), through the batch runner in this process (``limbtorch.runner.propose_captures``), and, when
Ray is installed, through the batch runner on a local Ray cluster of one worker per core (one torch thread each;
actors started and the model loaded in every call). Each call writes every file (nothing is resumed); frames/s is
frames over the median call.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import os
import shutil
import tempfile
from pathlib import Path

import limbtorch as lt
from benchmarks._detector_setup import capture, fitted_detector
from benchmarks.harness import Case, Metric
from limbtorch.cli import main
from limbtorch.runner import propose_captures

__all__ = ["cases"]

_GROUP = "runner"


def _folders(quick: bool) -> tuple[Path, list[Path], int]:
    """A model file and the capture folders, in a temporary folder removed at exit; frames per capture."""
    root = Path(tempfile.mkdtemp(prefix="limbtorch-bm-runner-"))
    atexit.register(shutil.rmtree, root, True)
    if quick:
        cap = lt.synthetic.make_capture(frames=40, views=4, size=(96, 128), seed=0, background_frames=8)
        config = lt.DetectorConfig(n_rays=600, max_candidates=256, top_k=8, crop_size_px=(8, 8),
                                   background_per_frame=6, background_fit_frames=8)
        det, start, per, count = lt.Detector.fit(cap, range(30), config, progress=False), 30, 3, 2
    else:
        cap = capture(seed=0)
        det = fitted_detector(cap, range(500), lt.DetectorConfig(), "seed0-600")  # the accuracy benchmark's model
        start, per, count = 500, 20, 3
    det.save(root / "model.safetensors")
    folders = []
    for i in range(count):
        frames = cap.frames(range(start + i * per, start + (i + 1) * per))
        trial = lt.Capture.from_tensors(cap.rig, frames, fps=cap.fps)
        folders.append(trial.save(root / "captures" / f"trial{i:02d}"))
    return root / "model.safetensors", folders, per


def cases(quick: bool) -> list[Case | Metric]:
    model, folders, per = _folders(quick)
    frames = per * len(folders)
    out = model.parent / "out"
    params = {"captures": len(folders), "frames_per_capture": per, "size": "96x128" if quick else "480x640"}

    def quiet(fn):  # noqa: ANN001, ANN202 - the commands' bars and lines are not what is timed
        def run() -> None:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                fn()
        return run

    def single_command() -> None:
        for f in folders:
            assert main(["propose", str(model), str(f), "-o", str(out / f"{f.name}.npz")]) == 0

    def batch_local() -> None:
        assert not propose_captures(model, folders, out, progress=False).failures

    repeats = 3 if quick else 5
    items: list[Case | Metric] = [
        Case(_GROUP, "single_capture_command", quiet(single_command), params, items=frames, repeats=repeats),
        Case(_GROUP, "batch_runner", quiet(batch_local), params, reference="single_capture_command", items=frames,
             repeats=repeats),
    ]
    try:
        import ray
    except ImportError:
        return items
    workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if not ray.is_initialized():
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        atexit.register(ray.shutdown)

    def batch_ray() -> None:
        assert not propose_captures(model, folders, out, ray=True, workers=workers, progress=False).failures

    items.append(Case(_GROUP, "batch_runner_ray", quiet(batch_ray), {**params, "ray_workers": workers},
                      reference="single_capture_command", items=frames, repeats=repeats))
    return items
