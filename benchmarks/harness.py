"""Benchmark harness: discovers ``benchmarks/bm_<group>.py`` modules, times their cases, writes JSON and Markdown.

A benchmark module defines ``cases(quick: bool) -> list[Case | Metric]``. Each :class:`Case` is a zero-argument
callable timed with ``torch.utils.benchmark.Timer`` (one warm-up call, then adaptive repeats or a fixed number
of single-call repeats; the timer synchronises the accelerator around each block, so CUDA work is counted).
Each :class:`Metric` is computed once (accuracy, IoU, a long job's frames per second).

Results of group ``g`` go to ``<results-dir>/g.json``; ``RESULTS.md`` is regenerated from every JSON file in
the results directory, one section per group with the command, the environment and a table.

Run ``python -m benchmarks --help``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import json
import os
import pkgutil
import platform
import subprocess
import sys
import timeit
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.benchmark import Timer
from torch.utils.benchmark.utils.timer import timer as _sync_timer

__all__ = ["Case", "Metric", "collect_environment", "discover", "main", "render_markdown", "run_groups",
           "time_case"]

_ROOT = Path(__file__).resolve().parents[1]
_DEFAULT_RESULTS = Path(__file__).resolve().parent / "results"
_PREFIX = "bm_"
# Adaptive timing: stop once IQR/median < threshold after min_run_time seconds, or at max_run_time seconds.
_ADAPTIVE = {False: {"threshold": 0.05, "min_run_time": 1.0, "max_run_time": 6.0},
             True: {"threshold": 0.2, "min_run_time": 0.05, "max_run_time": 0.5}}
_QUICK_MAX_REPEATS = 3


@dataclass(frozen=True)
class Case:
    """One timed call.

    Attributes:
        group: benchmark group (the ``<group>`` of ``bm_<group>.py``).
        name: case name, unique in the group.
        fn: the zero-argument timed call; set inputs up outside it.
        params: sizes and settings shown beside the timing (JSON-serialisable).
        reference: name of another case of the group; the ``ratio`` column is this median / its median.
        items: items processed per call (points, pixels, frames), for the throughput column.
        repeats: fixed number of single-call repeats (for slow calls); None = adaptive repeats.
    """

    group: str
    name: str
    fn: Callable[[], object]
    params: dict[str, Any] = field(default_factory=dict)
    reference: str | None = None
    items: int | None = None
    repeats: int | None = None


@dataclass(frozen=True)
class Metric:
    """A non-timing figure, computed once: ``compute()`` returns ``{name: value}`` (numbers or strings)."""

    group: str
    name: str
    compute: Callable[[], dict[str, float | str]]
    params: dict[str, Any] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------- discovery
def discover(package: str = "benchmarks") -> list[str]:
    """Sorted group names of the ``bm_<group>`` modules of ``package``."""
    pkg = importlib.import_module(package)
    return sorted(m.name[len(_PREFIX):] for m in pkgutil.iter_modules(pkg.__path__) if m.name.startswith(_PREFIX))


def _load_cases(group: str, package: str, quick: bool) -> tuple[list[Case | Metric], str]:
    """The group's cases, checked, and the first paragraph of its module docstring (its description)."""
    module = importlib.import_module(f"{package}.{_PREFIX}{group}")
    description = " ".join((module.__doc__ or "").strip().split("\n\n")[0].split())
    items = list(module.cases(quick))
    names: set[str] = set()
    for item in items:
        if not isinstance(item, Case | Metric):
            raise TypeError(f"{module.__name__}.cases: expected Case or Metric items, got {type(item).__name__}")
        if item.group != group:
            raise ValueError(f"{module.__name__}.cases: case {item.name!r} has group {item.group!r}, "
                             f"expected {group!r} (the module's group)")
        if item.name in names:
            raise ValueError(f"{module.__name__}.cases: duplicate case name {item.name!r}")
        names.add(item.name)
    for item in items:
        ref = getattr(item, "reference", None)
        if ref is not None and not any(isinstance(c, Case) and c.name == ref for c in items):
            raise ValueError(f"{module.__name__}.cases: case {item.name!r} has reference {ref!r}, "
                             "which is not a Case of the group")
    return items, description


# ---------------------------------------------------------------------------------------------------- timing
def time_case(case: Case, *, quick: bool = False) -> dict[str, Any]:
    """Time one case: a warm-up call, then repeats; per-call times in milliseconds.

    Returns:
        ``median_ms``, ``iqr_ms``, ``q25_ms``, ``q75_ms``, ``min_ms``, ``measurements`` (number of timed blocks),
        ``number_per_run`` (calls per block), ``throughput_per_s`` (items / median seconds, when ``items``).
    """
    case.fn()  # warm-up: lazy initialisation, allocator, caches
    _sync_timer()
    if case.repeats is not None:
        count = max(1, min(case.repeats, _QUICK_MAX_REPEATS) if quick else case.repeats)
        times = []
        for _ in range(count):  # fixed repeats of one call each, accelerator synchronised by the timer
            start = _sync_timer()
            case.fn()
            times.append(_sync_timer() - start)
        number = 1
    else:
        timer = Timer(stmt="fn()", globals={"fn": case.fn}, label=case.group, sub_label=case.name,
                      num_threads=torch.get_num_threads())
        measurement = timer.adaptive_autorange(**_ADAPTIVE[quick])
        times, number = list(measurement.times), measurement.number_per_run
    ms = np.asarray(times, dtype=np.float64) * 1e3
    q25, median, q75 = np.quantile(ms, [0.25, 0.5, 0.75])
    out: dict[str, Any] = {"median_ms": float(median), "iqr_ms": float(q75 - q25), "q25_ms": float(q25),
                           "q75_ms": float(q75), "min_ms": float(ms.min()), "measurements": int(ms.size),
                           "number_per_run": int(number)}
    if case.items is not None:
        out["items"] = int(case.items)
        out["throughput_per_s"] = float(case.items / (median * 1e-3))
    return out


def _run_group(items: list[Case | Metric], quick: bool, log: Callable[[str], None]) -> tuple[list[dict], int]:
    results: list[dict[str, Any]] = []
    failures = 0
    for item in items:
        entry: dict[str, Any] = {"name": item.name, "kind": "case" if isinstance(item, Case) else "metric",
                                 "params": dict(item.params)}
        start = timeit.default_timer()
        try:
            if isinstance(item, Case):
                entry["reference"] = item.reference
                entry.update(time_case(item, quick=quick))
                log(f"  {item.group}/{item.name}: median {entry['median_ms']:.3f} ms, IQR {entry['iqr_ms']:.3f} ms "
                    f"({entry['measurements']} x {entry['number_per_run']})")
            else:
                entry["values"] = {k: _jsonable(v) for k, v in item.compute().items()}
                log(f"  {item.group}/{item.name}: {entry['values']}")
        except Exception:  # noqa: BLE001 - one failing case must not stop the others
            failures += 1
            entry["error"] = traceback.format_exc(limit=-3).strip().splitlines()[-1]
            log(f"  {item.group}/{item.name}: FAILED\n{traceback.format_exc()}")
        entry["wall_s"] = timeit.default_timer() - start
        results.append(entry)
    medians = {r["name"]: r["median_ms"] for r in results if "median_ms" in r}
    for r in results:
        ref = r.get("reference")
        if ref is not None and "median_ms" in r:
            r["ratio"] = r["median_ms"] / medians[ref] if ref in medians else None
    return results, failures


def _jsonable(value: Any) -> float | str | int | bool | None:
    if isinstance(value, torch.Tensor | np.generic | np.ndarray):
        value = value.item()
    if isinstance(value, bool | int | float | str) or value is None:
        return value
    raise TypeError(f"metric values must be numbers or strings, got {type(value).__name__}")


# ---------------------------------------------------------------------------------------------------- environment
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _load_average() -> float | None:
    """1-minute load average (other processes on the machine inflate timings), None where unavailable."""
    try:
        return round(os.getloadavg()[0], 2)
    except (AttributeError, OSError):
        return None


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=_ROOT, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def _version(module: str) -> str | None:
    try:
        return str(importlib.import_module(module).__version__)
    except Exception:  # noqa: BLE001 - optional libraries
        return None


def collect_environment() -> dict[str, Any]:
    """Machine, library versions, threads, device, git commit (and dirtiness of the code) and date."""
    cv2_threads = None
    try:
        import cv2

        cv2_threads = int(cv2.getNumThreads())
    except Exception:  # noqa: BLE001
        pass
    cores = os.cpu_count()
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else cores
    device = "cpu"
    if torch.cuda.is_available():
        device = f"cuda ({torch.cuda.get_device_name(0)}) + cpu"
    commit = _git("rev-parse", "HEAD")
    # dirty = uncommitted changes to code that the benchmarks run (generated results excluded)
    status = _git("status", "--porcelain", "--", "limbtorch", "benchmarks", "pyproject.toml",
                  ":(exclude)benchmarks/results", ":(exclude)benchmarks/RESULTS.md")
    return {
        "platform": platform.platform(), "machine": platform.machine(), "cpu": _cpu_model(),
        "cores": cores, "usable_cores": usable, "python": platform.python_version(),
        "torch": torch.__version__, "kornia": _version("kornia"), "numpy": np.__version__,
        "opencv": _version("cv2"), "torch_threads": torch.get_num_threads(), "opencv_threads": cv2_threads,
        "device": device, "bench_device": os.environ.get("LIMBTORCH_BENCH_DEVICE", "cpu"), "git_commit": commit,
        "git_dirty": bool(status) if status is not None else None,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }


def _bench_on(env: dict[str, Any]) -> str:
    """' (timed on cuda)' when ``--device`` moved the timing groups off the CPU."""
    where = env.get("bench_device", "cpu")
    return "" if where == "cpu" else f" (timed on {where})"


def _env_line(env: dict[str, Any]) -> str:
    commit = (env.get("git_commit") or "unknown")[:10] + (" (dirty)" if env.get("git_dirty") else "")
    return (f"{env.get('cpu')} ({env.get('usable_cores')}/{env.get('cores')} cores), {env.get('platform')}, "
            f"device {env.get('device')}{_bench_on(env)} · Python {env.get('python')} · torch {env.get('torch')} · "
            f"kornia {env.get('kornia')} · numpy {env.get('numpy')} · opencv {env.get('opencv')} · "
            f"threads torch {env.get('torch_threads')} / opencv {env.get('opencv_threads')} · "
            f"load average {env.get('load_average_1m')} before / {env.get('load_average_1m_after')} after · "
            f"commit {commit} · {env.get('date')}")


# ---------------------------------------------------------------------------------------------------- markdown
def _fmt_params(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in params.items())


def _fmt_rate(rate: float | None) -> str:
    if rate is None:
        return ""
    for scale, unit in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if rate >= scale:
            return f"{rate / scale:.3g} {unit}/s"
    return f"{rate:.3g} /s"


def _fmt_value(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _group_section(data: dict[str, Any]) -> list[str]:
    lines = [f"## {data['group']}", ""]
    if data.get("description"):
        lines += [data["description"], ""]
    lines += [f"Command: `{data['command']}`" + (" (quick)" if data.get("quick") else ""), "",
              f"Environment: {_env_line(data.get('environment', {}))}", ""]
    cases = [r for r in data["results"] if r["kind"] == "case"]
    metrics = [r for r in data["results"] if r["kind"] == "metric"]
    if cases:
        lines += ["| case | params | median (ms) | IQR (ms) | runs | throughput | time ratio vs reference |",
                  "|---|---|---:|---:|---:|---:|---|"]
        for r in cases:
            if "error" in r:
                lines.append(f"| {r['name']} | {_fmt_params(r['params'])} | failed: {r['error']} | | | | |")
                continue
            ratio = r.get("ratio")
            ratio_s = "" if r.get("reference") is None else (
                f"{ratio:.3g}× {r['reference']}" if ratio is not None else f"n/a ({r['reference']} failed)")
            lines.append(f"| {r['name']} | {_fmt_params(r['params'])} | {r['median_ms']:.3f} | {r['iqr_ms']:.3f} | "
                         f"{r['measurements']}×{r['number_per_run']} | {_fmt_rate(r.get('throughput_per_s'))} | "
                         f"{ratio_s} |")
        lines.append("")
    if metrics:
        lines += ["| metric | params | values |", "|---|---|---|"]
        for r in metrics:
            vals = f"failed: {r['error']}" if "error" in r else ", ".join(
                f"{k}={_fmt_value(v)}" for k, v in r["values"].items())
            lines.append(f"| {r['name']} | {_fmt_params(r['params'])} | {vals} |")
        lines.append("")
    return lines


def render_markdown(results_dir: Path) -> str:
    """RESULTS.md text from every ``*.json`` in ``results_dir``, one section per group, sorted by group."""
    lines = ["# Benchmark results", "",
             "Generated by `python -m benchmarks` from `benchmarks/results/*.json`; do not edit by hand. "
             "Times are per call: median and interquartile range over the timed runs "
             "(runs = timed blocks × calls per block). Time ratio = this case's median / the reference case's "
             "median, measured in the same run (< 1 is faster than the reference).", ""]
    for path in sorted(Path(results_dir).glob("*.json")):
        try:
            lines += _group_section(json.loads(path.read_text()))
        except (ValueError, KeyError, TypeError) as err:
            lines += [f"## {path.stem}", "", f"Unreadable results file `{path.name}`: {err}", ""]
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------------------------------------------- driver
def run_groups(groups: Sequence[str], *, quick: bool = False, results_dir: Path = _DEFAULT_RESULTS,
               markdown_path: Path | None = None, package: str = "benchmarks", command: str | None = None,
               log: Callable[[str], None] = print) -> int:
    """Run the given groups, write ``<results_dir>/<group>.json`` and regenerate the Markdown.

    A group whose module fails to import or to build its cases is reported (traceback) and skipped; its old
    JSON is left alone. A failing case is recorded with its error. Returns 0 if everything ran, else 1.
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    markdown_path = Path(markdown_path) if markdown_path is not None else results_dir.parent / "RESULTS.md"
    command = command or "python -m benchmarks " + " ".join(sys.argv[1:])
    env = collect_environment()
    failed: list[str] = []
    for group in groups:
        log(f"[{group}]")
        try:
            items, description = _load_cases(group, package, quick)
        except Exception:  # noqa: BLE001 - a broken module must not kill the others
            log(f"  {group}: module failed\n{traceback.format_exc()}")
            failed.append(group)
            continue
        load = _load_average()
        results, failures = _run_group(items, quick, log)
        del items
        if failures:
            failed.append(group)
        data = {"group": group, "description": description, "command": command.strip(), "quick": quick,
                "environment": {**env, "load_average_1m": load, "load_average_1m_after": _load_average()},
                "results": results}
        (results_dir / f"{group}.json").write_text(json.dumps(data, indent=2) + "\n")
    markdown_path.write_text(render_markdown(results_dir))
    log(f"wrote {results_dir} and {markdown_path}")
    if failed:
        log(f"FAILED groups: {', '.join(failed)}")
        return 1
    return 0


def _set_threads(count: int) -> None:
    torch.set_num_threads(count)
    try:
        import cv2

        cv2.setNumThreads(count)
    except ImportError:
        pass


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m benchmarks``."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    parser.add_argument("groups", nargs="*", metavar="GROUP", help="groups to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats (smoke run)")
    parser.add_argument("--results-dir", type=Path, default=None,
                        help=f"where <group>.json goes (default {_DEFAULT_RESULTS.relative_to(_ROOT)})")
    parser.add_argument("--markdown", type=Path, default=None,
                        help="Markdown output (default benchmarks/RESULTS.md, or DIR/RESULTS.md with --results-dir)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch and OpenCV intra-op threads (default: torch's own default); recorded")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None,
                        help="where the detector and scaling groups run (default: cpu); recorded")
    parser.add_argument("--list", action="store_true", help="list the groups and exit")
    args = parser.parse_args(argv)
    if args.device is not None:
        if args.device == "cuda" and not torch.cuda.is_available():
            parser.error("--device cuda: torch sees no CUDA device")
        os.environ["LIMBTORCH_BENCH_DEVICE"] = args.device  # benchmarks._detector_setup.bench_device reads it
    if args.threads is not None:
        if args.threads < 1:
            parser.error(f"--threads: expected a positive count, got {args.threads}")
        _set_threads(args.threads)
    known = discover()
    if args.list:
        print("\n".join(known))
        return 0
    unknown = [g for g in args.groups if g not in known]
    if unknown:
        parser.error(f"unknown group(s) {unknown}; known: {known}")
    if args.results_dir is None:
        results_dir, markdown = _DEFAULT_RESULTS, args.markdown or _DEFAULT_RESULTS.parent / "RESULTS.md"
    else:
        results_dir, markdown = args.results_dir, args.markdown or args.results_dir / "RESULTS.md"
    argv_s = " ".join(sys.argv[1:] if argv is None else argv)
    return run_groups(args.groups or known, quick=args.quick, results_dir=results_dir, markdown_path=markdown,
                      command=f"python -m benchmarks {argv_s}".strip())
