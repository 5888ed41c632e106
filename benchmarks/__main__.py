"""``python -m benchmarks [--quick] [GROUP ...] [--results-dir DIR]``: run the benchmark groups."""

from __future__ import annotations

from benchmarks.harness import main

__all__: list[str] = []

if __name__ == "__main__":
    raise SystemExit(main())
