"""The Ray backend of ``propose_captures`` (``pip install "limbtorch[ray]"``).

Workers are Ray actors, one CPU each: each loads the model once (its file's bytes, put once in Ray's object store)
and proposes chunks ``(capture folder, frame numbers)``, opening the capture itself (the last few stay open); it
returns the proposal arrays. Ray's ``ActorPool`` hands the chunks of every capture to whichever worker is free. The
driver opens each capture only to plan it (cameras, frames, resumable chunks), keeps the chunks that come back in
``<out>.parts/`` and writes each file atomically once its chunks are in (``single._assemble``), exactly as the
single process does. Frames draw from their own random streams, so the files are the same bit for bit.
"""

from __future__ import annotations

import tempfile
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from limbtorch._check import check_count
from limbtorch.capture import Capture
from limbtorch.detector import Detector
from limbtorch.runner.results import _FAILURES, CaptureResult, _failure, _Reporter
from limbtorch.runner.single import (
    _arrays,
    _assemble,
    _open_checked,
    _Plan,
    _plan,
    _save_npz_atomic,
    content_key,
    detector_for,
)

__all__ = ["run"]

_OPEN_CAPTURES = 2  # captures a worker keeps open (opening a video folder decodes it once to index its frames)


def import_ray() -> Any:
    """The ``ray`` module; ImportError with the install command when it is missing."""
    try:
        import ray
    except ImportError as err:
        raise ImportError("ray: the Ray backend needs Ray, which is not installed; pip install 'limbtorch[ray]'"
                          ) from err
    return ray


class _Worker:
    """One Ray actor: the model, loaded once, and the captures it opened last."""

    def __init__(self, model: bytes, threads: int) -> None:
        torch.set_num_threads(threads)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.safetensors"
            path.write_bytes(model)
            self.detector = Detector.load(path)
        self.captures: OrderedDict[str, tuple[Capture, Detector]] = OrderedDict()

    def propose(self, key: tuple[int, int], capture: str, numbers: list[int]
                ) -> tuple[tuple[int, int], dict[str, np.ndarray] | None, str | None]:
        """``(key, arrays, None)``, or ``(key, None, error)`` when the capture cannot be read here."""
        try:
            cap, detector = self._open(capture)
            position = {n: i for i, n in enumerate(cap.frame_numbers)}
            lacking = [n for n in numbers if n not in position]
            if lacking:
                raise ValueError(f"{capture}: a worker finds no frame {lacking[:5]}; every node must see the same "
                                 "capture files")
            return key, _arrays(detector, cap, [position[n] for n in numbers]), None
        except _FAILURES as err:
            return key, None, _failure(err)

    def _open(self, capture: str) -> tuple[Capture, Detector]:
        if capture not in self.captures:
            cap = Capture.open(capture)
            self.captures[capture] = cap, detector_for(self.detector, cap)
            while len(self.captures) > _OPEN_CAPTURES:
                self.captures.popitem(last=False)
        self.captures.move_to_end(capture)
        return self.captures[capture]


@dataclass
class _Job:
    """A capture in flight: its plan, when it started, and the chunks still out."""

    capture: Path
    plan: _Plan
    start: float
    left: set[int] = field(default_factory=set)


def run(det: Detector, model: bytes, key: Any, pairs: list[tuple[Path, Path]], frames: str | None, chunk_frames: int,
        report: _Reporter, *, address: str | None, workers: int | None) -> list[CaptureResult]:
    """Every (capture, output) pair on Ray, workers loading ``model`` (a model file's bytes), chunks keyed by ``key``
    (``content_key``). ``address`` None is the cluster this process is connected to, else a
    new local one; otherwise ``ray.init(address=...)``. A cluster started here is shut down at the end."""
    ray = import_ray()
    from ray.util import ActorPool

    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False)
    try:
        count = workers if workers is not None else max(1, int(ray.cluster_resources().get("CPU", 1)))
        check_count(count, "workers")
        actor = ray.remote(num_cpus=1)(_Worker)
        shared = ray.put(model)
        pool = ActorPool([actor.remote(shared, 1) for _ in range(count)])
        return _drive(pool, det, key, pairs, frames, chunk_frames, report)
    finally:
        if started:
            ray.shutdown()


def _drive(pool: Any, det: Detector, key: Any, pairs: list[tuple[Path, Path]], frames: str | None,
           chunk_frames: int, report: _Reporter) -> list[CaptureResult]:
    """Plan each capture and submit its chunks, taking in whatever came back meanwhile; then take in the rest."""
    results: list[CaptureResult | None] = [None] * len(pairs)
    jobs: dict[int, _Job] = {}

    def end(i: int, capture: Path, out: Path, start: float, error: BaseException | None = None) -> None:
        done = 0 if error is not None else jobs[i].plan.frames
        results[i] = report.done(CaptureResult(capture, out, done, time.perf_counter() - start,
                                               None if error is None else _failure(error)))

    def take(reply: tuple[tuple[int, int], dict[str, np.ndarray] | None, str | None]) -> None:
        (i, c), arrays, error = reply
        job = jobs[i]
        if results[i] is not None:  # that capture failed already
            return
        try:
            if error is not None:
                raise ValueError(error)
            _save_npz_atomic(job.plan.part(c), arrays)  # type: ignore[arg-type]
            report.chunk(len(job.plan.chunks[c]))
            job.left.discard(c)
            if not job.left:
                _assemble(job.plan, det)
                end(i, job.capture, job.plan.out, job.start)
        except _FAILURES as err:
            end(i, job.capture, job.plan.out, job.start, err)

    for i, (capture, out) in enumerate(pairs):
        start = time.perf_counter()
        try:
            cap, positions, _ = _open_checked(det, capture, frames)  # the workers make their own for its cameras
            plan = _plan(cap, positions, out, content_key(key, capture), chunk_frames)
            todo = {c for c in range(len(plan.chunks)) if not plan.part(c).exists()}
            job = jobs[i] = _Job(capture, plan, start, todo)
            report.chunk(plan.frames - sum(len(plan.chunks[c]) for c in job.left))  # chunks kept by an earlier run
            if not job.left:
                _assemble(plan, det)
                end(i, capture, out, start)
        except _FAILURES as err:
            end(i, capture, out, start, err)
            continue
        for c in sorted(job.left):
            pool.submit(lambda a, v: a.propose.remote(*v), ((i, c), str(capture.resolve()), plan.numbers[c]))
        while pool.has_next():  # take in what came back while this capture was planned, without waiting
            try:
                take(pool.get_next_unordered(timeout=0))
            except TimeoutError:
                break
    while pool.has_next():
        take(pool.get_next_unordered())
    return [r for r in results if r is not None]
