"""``propose`` of one frame under the detector's main configurations, calls alternated in one process (so every
configuration sees the same machine; separate runs on this shared 2-core machine drift by up to 2x).

    python -m benchmarks.alternate_configs [--repeats 15]

Uses the ``detector`` group's cached model (subject 0, fit on frames 0-499; fitted on first use).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import limbtorch as lt
from benchmarks._detector_setup import capture, fitted_detector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(2)
    cap = capture(seed=0)
    det = fitted_detector(cap, range(500), lt.DetectorConfig(), "seed0-600")
    channel = fitted_detector(cap, range(500), lt.DetectorConfig(silhouette_channel=True), "seed0-600")
    frames = cap.frames([550])
    cases = {"defaults (person, views, 3 of 4 views, sides)": det,
             "paper (world, composite, every view)": det.with_config(search="world", appearance="composite",
                                                                      min_views=None, sides="any", apart_m=None,
                                                                      support_m=None),
             "silhouette channel": channel,
             "person, composite": det.with_config(appearance="composite"),
             "every view": det.with_config(min_views=None),
             "sides any": det.with_config(sides="any")}
    for _ in range(2):  # warm-up
        for d in cases.values():
            d.propose(frames)
    seconds: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(args.repeats):
        for name, d in cases.items():
            start = time.perf_counter()
            d.propose(frames)
            seconds[name].append(time.perf_counter() - start)
    for name, values in seconds.items():
        q = statistics.quantiles(values, n=4)
        print(f"{name}: median {1e3 * statistics.median(values):.1f} ms (IQR {1e3 * (q[2] - q[0]):.1f}), "
              f"{len(values)} alternated calls, 2 threads")


if __name__ == "__main__":
    main()
