"""How ``Detector.propose`` grows, on the CPU (or ``--device cuda``): one frame, 7 limbs, the default config, against
the number of cameras (2, 4, 8, 12, 16 on the built-in ring at 640x480), the candidates scored per limb (512 to 8,192,
``max_candidates``, with ``n_rays`` scaled alike so that the search finds them) and the image size (320x240 to
1920x1080, 4 cameras). One model: the detector benchmark's (4 cameras at 640x480, frames 0-499 of subject 0), moved to
each rig by ``runner.detector_for`` (the view-relative models; a silhouette model fitted on the rig's own background
frames, as ``fit`` makes it, for every point including the training rig's, so that each point's silhouettes come alike);
frame 550 of the capture that rig sees. Each axis is a table (ratio: time / the smallest point's) and a metric: the
fitted exponent (least-squares slope of log time against log size, from the table's own runs), each point's median, the
peak memory of one call (tensor bytes: ``torch.cuda.max_memory_allocated`` on a GPU; on the CPU the running sum of the
allocations and frees that ``torch.profiler`` records with ``profile_memory=True``), and what the points took to set up
(the background fit of each new rig) or found (candidates scored per limb)."""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

import limbtorch as lt
from benchmarks._detector_setup import bench_device, capture, fitted_detector, stage_inputs
from benchmarks.harness import Case, Metric
from limbtorch.training import fit_background

__all__ = ["cases"]

_GROUP = "scaling"
_FRAME = 550  # a test frame (the model is fitted on frames 0-499), the detector benchmark's
_CAMERAS = {False: (2, 4, 8, 12, 16), True: (2, 4)}
_CANDIDATES = {False: (512, 1024, 2048, 4096, 8192), True: (512, 1024)}
_SIZES = {False: ((240, 320), (480, 640), (720, 1280), (1080, 1920)), True: ((240, 320), (480, 640))}
_REPEATS = 5  # timed calls per point (the harness: 3 with --quick), after one warm-up call
_MIB = float(1 << 20)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class _Timed:
    """A point's call that keeps the time of each of its runs (perf_counter, accelerator synchronised), so that the
    axis metric fits its exponent to the table's own runs rather than timing every point again."""

    fn: Callable[[], object]
    device: torch.device
    times: list[float] = field(default_factory=list)

    def __call__(self) -> object:
        _sync(self.device)
        start = time.perf_counter()
        out = self.fn()
        _sync(self.device)
        self.times.append(time.perf_counter() - start)
        return out

    def median_s(self) -> float:
        """Median of the runs after the first (the harness's warm-up); runs three more if the table did not."""
        while len(self.times) < 4:
            self()
        return statistics.median(self.times[1:])


@dataclass
class _Point:
    """One point of an axis: its label, the size it is plotted against, its detector and frame, its call."""

    label: str
    size: float
    det: lt.Detector
    frames: torch.Tensor
    params: dict
    setup: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.call = _Timed(lambda: self.det.propose(self.frames), self.det.rig.device)


def _peak_mib(fn: Callable[[], object], device: torch.device) -> float:
    """Peak tensor memory allocated during one call of ``fn`` beyond what was held before, MiB."""
    if device.type == "cuda":
        _sync(device)
        base = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        _sync(device)
        return (torch.cuda.max_memory_allocated(device) - base) / _MIB
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                    if e.name() == "[memory]" and e.device_type() == torch.autograd.DeviceType.CPU)
    return max(itertools.accumulate(n for _, n in events), default=0) / _MIB


def _slope(sizes: list[float], times: list[float]) -> float:
    """Least-squares slope of log(time) against log(size): time ~ size^slope."""
    x = [math.log(s) for s in sizes]
    y = [math.log(t) for t in times]
    mx, my = statistics.fmean(x), statistics.fmean(y)
    return sum((a - mx) * (b - my) for a, b in zip(x, y, strict=True)) / sum((a - mx) ** 2 for a in x)


class _Rigs:
    """The detector moved to the built-in ring of V cameras at (H, W), made once per rig (the 4-camera 640x480 rig
    serves all three axes): made on the CPU, then moved with its frame to ``device`` (``--device``)."""

    def __init__(self, det: lt.Detector, device: torch.device) -> None:
        self.det, self.device = det, device
        self.made: dict[tuple[int, int, int], tuple[lt.Detector, torch.Tensor, dict]] = {}

    def __call__(self, views: int, size: tuple[int, int]) -> tuple[lt.Detector, torch.Tensor, dict]:
        """The detector on the rig (``runner.detector_for``) with a silhouette model fitted on the rig's own
        background frames, frame ``_FRAME`` of the capture it sees (subject 0's walk), the seconds the move took."""
        key = (views, *size)
        if key not in self.made:
            rig = lt.synthetic.make_rig(views, size, dtype=self.det.rig.dtype, device=self.det.rig.device)
            cap = lt.synthetic.make_capture(frames=600, seed=0, rig=rig)  # as the training capture: the same walk
            start = time.perf_counter()
            moved = lt.runner.detector_for(self.det, cap)
            if moved is self.det:  # the training cameras: a silhouette model fitted as on the others
                moved = self.det.with_background(fit_background(cap, self.det.config))
            self.made[key] = (moved.to(self.device), cap.frames([_FRAME]).to(self.device),
                              {"move_s": time.perf_counter() - start})
        return self.made[key]


def _axis_metric(axis: str, size: str, points: list[_Point], extra: Callable[[list[float]], dict] | None = None
                 ) -> Metric:
    def compute() -> dict[str, float | str]:
        medians = [p.call.median_s() for p in points]
        out: dict[str, float | str] = {"exponent": _slope([p.size for p in points], medians)}
        if extra is not None:
            out.update(extra(medians))
        for p, m in zip(points, medians, strict=True):
            out[f"ms_{p.label}"] = m * 1e3
            out[f"peak_mib_{p.label}"] = _peak_mib(p.call.fn, p.det.rig.device)
            out.update({f"{k}_{p.label}": v for k, v in p.setup.items()})
        return out

    return Metric(_GROUP, f"{axis}_exponent", compute, {"points": [p.label for p in points], "size": size})


def _cases(axis: str, points: list[_Point]) -> list[Case]:
    ref = f"{axis}_{points[0].label}"
    return [Case(_GROUP, f"{axis}_{p.label}", p.call, p.params, reference=None if i == 0 else ref, items=1,
                 repeats=_REPEATS) for i, p in enumerate(points)]


def _camera_points(rigs: _Rigs, quick: bool) -> list[_Point]:
    points = []
    for n in _CAMERAS[quick]:
        moved, frames, setup = rigs(n, (480, 640))
        points.append(_Point(str(n), n, moved, frames, {"views": n, "size": [480, 640]}, setup))
    return points


def _candidate_points(rigs: _Rigs, quick: bool) -> list[_Point]:
    moved, frames, _ = rigs(4, (480, 640))
    default = moved.config
    points = []
    for k in _CANDIDATES[quick]:
        n_rays = math.ceil(default.n_rays * max(1.0, k / default.max_candidates))
        at_k = moved.with_config(max_candidates=k, n_rays=n_rays)
        points.append(_Point(str(k), k, at_k, frames, {"views": 4, "size": [480, 640], "candidates_per_limb": k,
                                                      "n_rays": n_rays}))
    for p in points:  # what the search found: the candidates each limb has to score
        p.setup["scored_min"] = int(stage_inputs(p.det, p.frames)[2].sum(-1).min())
    return points


def _size_points(rigs: _Rigs, quick: bool) -> list[_Point]:
    points = []
    for h, w in _SIZES[quick]:
        moved, frames, setup = rigs(4, (h, w))
        points.append(_Point(f"{w}x{h}", h * w, moved, frames, {"views": 4, "size": [h, w]}, setup))
    return points


def cases(quick: bool) -> list[Case | Metric]:
    """One table and one metric per axis: cameras, candidates per limb, image size."""
    rigs = _Rigs(fitted_detector(capture(seed=0), range(500), lt.DetectorConfig(), "seed0-600"),  # bm_detector's
                 bench_device())
    cameras, candidates, sizes = _camera_points(rigs, quick), _candidate_points(rigs, quick), _size_points(rigs, quick)

    def camera_ratio(medians: list[float]) -> dict[str, float | str]:
        by = dict(zip([p.size for p in cameras], medians, strict=True))
        return {"ratio_16_over_4": by[16] / by[4]} if 16 in by else {}  # issue 19's target: <= 4.5

    return [*_cases("cameras", cameras), _axis_metric("cameras", "cameras", cameras, camera_ratio),
            *_cases("candidates", candidates), _axis_metric("candidates", "candidates per limb", candidates),
            *_cases("image", sizes), _axis_metric("image", "pixels per image", sizes)]
