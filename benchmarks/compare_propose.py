"""Behaviour check across a refactor: fit and propose on a fixed built-in capture, save or compare the result.

    python -m benchmarks.compare_propose --save before.pt              # at the old commit (PYTHONPATH=old tree)
    python -m benchmarks.compare_propose --against before.pt           # at the new one: same top-K, scores to 1e-6

Uses the public API only (``Detector.fit``, ``propose``, ``score``), so the same script runs against both trees.
Compares positions, axes, training indices and validity exactly, log ratios to 1e-6 relative.
"""

from __future__ import annotations

import argparse
import sys

import torch

import limbtorch as lt


def run() -> dict[str, torch.Tensor]:
    """Fit on frames 0-39 of a small built-in capture, propose on 40-59, score fixed points."""
    torch.manual_seed(0)
    cap = lt.synthetic.make_capture(frames=60, views=4, size=(120, 160), seed=0, background_frames=20)
    config = lt.DetectorConfig(n_rays=800, max_candidates=256, top_k=10, background_per_frame=6)
    det = lt.Detector.fit(cap, range(40), config, progress=False)
    props = det.propose(cap.frames(range(40, 60)))
    points = props.position[:, 0] + 0.01  # (B, K, 3) near the head proposals
    score = det.score(cap.frames(range(40, 60)), "head", torch.nan_to_num(points))
    return {"position": props.position, "axis": props.axis, "rotation": props.rotation,
            "log_ratio": props.log_ratio, "train_index": props.train_index, "valid": props.valid, "score": score}


def compare(now: dict[str, torch.Tensor], before: dict[str, torch.Tensor]) -> list[str]:
    """What differs; empty when the run matches."""
    problems = []
    for name in ("position", "axis", "rotation", "train_index", "valid"):
        if not torch.equal(now[name], before[name]):
            diff = (now[name].double() - before[name].double()).abs().nan_to_num().max()
            problems.append(f"{name}: differs (max abs {float(diff):.3g})")
    for name in ("log_ratio", "score"):
        a, b = now[name].double(), before[name].double()
        same_inf = torch.equal(torch.isfinite(a), torch.isfinite(b)) and torch.equal(a[~torch.isfinite(a)],
                                                                                    b[~torch.isfinite(b)])
        fin = torch.isfinite(a) & torch.isfinite(b)
        rel = ((a - b).abs() / b.abs().clamp_min(1e-12))[fin].max() if fin.any() else torch.tensor(0.0)
        if not same_inf or rel > 1e-6:
            problems.append(f"{name}: max relative difference {float(rel):.3g}, same non-finite: {same_inf}")
        print(f"{name}: max relative difference {float(rel):.3g}")
    return problems


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--save", help="write this run's outputs here")
    p.add_argument("--against", help="compare this run with outputs saved by --save")
    args = p.parse_args(argv)
    now = run()
    print(f"limbtorch from {lt.__file__}; valid proposals {int(now['valid'].sum())} of {now['valid'].numel()}")
    if args.save:
        torch.save(now, args.save)
    if args.against:
        problems = compare(now, torch.load(args.against))
        print("\n".join(problems) or "same top-K points, train indices and validity; scores within 1e-6 relative")
        return 1 if problems else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
