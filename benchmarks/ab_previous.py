"""Speed of this tree against an earlier commit, in one process: calls alternated, so both see the same machine.

    python -m benchmarks.ab_previous REV [--repeats 15] [--model benchmarks/.cache/detector-....safetensors]

The earlier commit's package is unpacked from git into a temporary folder as ``limbtorch_previous`` (its imports
renamed), both are given the same inputs (the carving benchmark's scene: 4 views at 640x480, a 2 m box; with
``--model``, one frame of the built-in capture for ``propose``), their results are checked equal, and each case
prints both medians and their ratio. Timings of separate runs on this shared 2-core machine drift by up to 1.5x;
alternated calls do not.
"""

from __future__ import annotations

import argparse
import importlib
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

import limbtorch as lt
from benchmarks.bm_carving import scene
from limbtorch.carving import ray_table, sample_candidates, visual_hull
from limbtorch.viz import reproject_hull

_ROOT = Path(__file__).resolve().parents[1]


def load_previous(rev: str, folder: Path):
    """The package as of ``rev``, importable as ``limbtorch_previous``."""
    archive = folder / "previous.tar"
    subprocess.run(["git", "-C", str(_ROOT), "archive", "-o", str(archive), rev, "limbtorch"], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(folder, filter="data")
    package = folder / "limbtorch_previous"
    (folder / "limbtorch").rename(package)
    for path in package.rglob("*.py"):
        text = re.sub(r"\blimbtorch(?=[.\s])", "limbtorch_previous", path.read_text())
        path.write_text(text)
    sys.path.insert(0, str(folder))
    return importlib.import_module("limbtorch_previous")


def _alternate(now: Callable[[], object], before: Callable[[], object], repeats: int) -> tuple[float, float]:
    now(), before()  # warm-up
    t_now, t_before = [], []
    for _ in range(repeats):
        for fn, out in ((before, t_before), (now, t_now)):
            start = time.perf_counter()
            fn()
            out.append(time.perf_counter() - start)
    return statistics.median(t_now) * 1e3, statistics.median(t_before) * 1e3


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rev", help="the earlier commit (e.g. HEAD~3)")
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--model", type=Path, default=None, help="a detector file both versions read (adds propose)")
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        old = load_previous(args.rev, Path(tmp))
        rig, masks, box = scene()
        rig_old = old.CameraRig(rig.K, rig.dist, rig.R, rig.t, rig.image_size, rig.names)
        table, table_old = ray_table(rig), old.carving.ray_table(rig_old)
        hull = visual_hull(masks, rig, box, 0.02)
        hull_old = old.carving.visual_hull(masks, rig_old, box, 0.02)
        reproject_old = (getattr(old.carving, "reproject_hull", None)
                         or importlib.import_module(f"{old.__name__}.viz").reproject_hull)

        def rays(sample: Callable, r: object, t: object, **kw: object) -> object:
            return sample(masks, r, box[None], 20000, 0.05, torch.Generator().manual_seed(0), max_steps=40, rays=t,
                          **kw)

        cases = {
            "sample_candidates_rays": (lambda: rays(sample_candidates, rig, table),
                                       lambda: rays(old.carving.sample_candidates, rig_old, table_old)),
            "sample_candidates_hull": (lambda: rays(sample_candidates, rig, None, sampler="hull"),
                                       lambda: rays(old.carving.sample_candidates, rig_old, None, sampler="hull")),
            "visual_hull": (lambda: visual_hull(masks, rig, box, 0.02),
                            lambda: old.carving.visual_hull(masks, rig_old, box, 0.02)),
            "visual_hull_dense": (lambda: visual_hull(masks, rig, box, 0.02, coarse=1),
                                  lambda: old.carving.visual_hull(masks, rig_old, box, 0.02, coarse=1)),
            "reproject_hull": (lambda: reproject_hull(hull, rig), lambda: reproject_old(hull_old, rig_old)),
        }
        a, b = cases["sample_candidates_rays"][0](), cases["sample_candidates_rays"][1]()
        same = torch.equal(a.points, b.points) and torch.equal(a.valid, b.valid)
        same &= torch.equal(hull.occupied, hull_old.occupied)
        same &= torch.equal(reproject_hull(hull, rig), reproject_old(hull_old, rig_old))
        if args.model is not None:
            det, det_old = lt.Detector.load(args.model), old.Detector.load(args.model)
            frames = lt.synthetic.make_capture(frames=600, views=4, size=(480, 640), seed=0).frames([550])
            cases["propose_one_frame"] = (lambda: det.propose(frames), lambda: det_old.propose(frames))
            pa, pb = det.propose(frames), det_old.propose(frames)
            same &= torch.equal(pa.position, pb.position) and torch.equal(pa.log_ratio, pb.log_ratio)
        print(f"results equal to {args.rev}'s: {same}")
        for name, (now, before) in cases.items():
            t_now, t_before = _alternate(now, before, args.repeats)
            print(f"{name}: {args.rev} {t_before:.1f} ms, now {t_now:.1f} ms, ratio {t_now / t_before:.3f} "
                  f"(medians of {args.repeats} alternated calls, {args.threads} threads)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
