"""The benchmark harness runs a tiny fake benchmark package into a temporary results dir (no timings asserted)."""

from __future__ import annotations

import json
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from benchmarks import harness

_TINY = '''
"""Tiny fake group: sums and sorts.

Not part of the description."""
from benchmarks.harness import Case, Metric

def cases(quick):
    data = list(range(100))
    return [
        Case("tiny", "sum_ref", lambda: sum(data), params={"n": 100}, items=100),
        Case("tiny", "sorted", lambda: sorted(data), params={"n": 100}, reference="sum_ref", items=100),
        Case("tiny", "fixed", lambda: max(data), reference="sum_ref", repeats=5),
        Case("tiny", "boom", lambda: 1 / 0),
        Metric("tiny", "accuracy", lambda: {"acc": 0.5, "note": "ok"}, params={"seed": 0}),
    ]
'''


@pytest.fixture
def fake_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    name = f"fakebench_{tmp_path.name.replace('-', '_')}"
    pkg = tmp_path / "src" / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "bm_tiny.py").write_text(textwrap.dedent(_TINY))
    (pkg / "bm_broken.py").write_text("raise RuntimeError('broken on purpose')\n")
    (pkg / "bm_badref.py").write_text("from benchmarks.harness import Case\n"
                                      "def cases(quick):\n    return [Case('badref', 'a', int, reference='nope')]\n")
    (pkg / "helper.py").write_text("")  # not a bm_ module: not a group
    monkeypatch.syspath_prepend(str(tmp_path / "src"))
    yield name
    for mod in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
        del sys.modules[mod]


def test_discover_lists_bm_modules(fake_package: str) -> None:
    assert harness.discover(fake_package) == ["badref", "broken", "tiny"]


def test_run_writes_json_and_markdown(fake_package: str, tmp_path: Path) -> None:
    results, md = tmp_path / "out" / "results", tmp_path / "out" / "RESULTS.md"
    results.mkdir(parents=True)
    (results / "old.json").write_text(json.dumps({"group": "old", "command": "python -m benchmarks old",
                                                  "environment": {}, "results": []}))
    logs: list[str] = []
    rc = harness.run_groups(["tiny", "broken", "badref"], quick=True, results_dir=results, markdown_path=md,
                            package=fake_package, command="python -m benchmarks --quick", log=logs.append)
    assert rc == 1  # the broken module and the failing case make the run fail, after the others ran
    assert "broken on purpose" in "\n".join(logs) and "nope" in "\n".join(logs)
    assert not (results / "broken.json").exists() and not (results / "badref.json").exists()
    data = json.loads((results / "tiny.json").read_text())
    assert data["group"] == "tiny" and data["quick"] is True and data["command"] == "python -m benchmarks --quick"
    env = data["environment"]
    for key in ("platform", "cpu", "cores", "python", "torch", "kornia", "numpy", "opencv", "torch_threads",
                "device", "git_commit", "git_dirty", "date", "load_average_1m"):
        assert key in env
    by_name = {r["name"]: r for r in data["results"]}
    assert list(by_name) == ["sum_ref", "sorted", "fixed", "boom", "accuracy"]
    ref, srt, fixed = by_name["sum_ref"], by_name["sorted"], by_name["fixed"]
    assert ref["median_ms"] > 0 and ref["iqr_ms"] >= 0 and ref["throughput_per_s"] > 0
    assert srt["ratio"] == pytest.approx(srt["median_ms"] / ref["median_ms"])
    assert fixed["measurements"] == 3 and fixed["number_per_run"] == 1  # --quick caps fixed repeats at 3
    assert "ZeroDivisionError" in by_name["boom"]["error"]
    assert by_name["accuracy"]["values"] == {"acc": 0.5, "note": "ok"}
    text = md.read_text()
    assert "## tiny" in text and "## old" in text  # regenerated from every JSON file present
    assert "| sorted | n=100 |" in text and "× sum_ref" in text and "acc=0.5" in text and "failed:" in text
    assert "Command: `python -m benchmarks --quick`" in text
    assert data["description"] == "Tiny fake group: sums and sorts." and "Tiny fake group: sums and sorts." in text
    assert "Not part" not in text


def test_main_rejects_unknown_group(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        harness.main(["no_such_group"])
    assert info.value.code == 2
    assert "no_such_group" in capsys.readouterr().err


def test_main_rejects_non_positive_threads(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        harness.main(["--threads", "0"])
    assert info.value.code == 2
    assert "--threads" in capsys.readouterr().err


def test_host_round_trips_counts_and_puts_the_tensor_methods_back(capture, detector) -> None:
    # The detector group's count wraps torch.Tensor's methods for one propose call; they must be the originals
    # afterwards, also when the call fails.
    import torch

    from benchmarks.bm_detector import _TO_HOST, _host_round_trips

    originals = {name: getattr(torch.Tensor, name) for name in (*_TO_HOST, "nonzero")}
    own = set(vars(torch.Tensor))
    counts = _host_round_trips(detector, capture.frames([30]))
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total") and counts["nonzero"] > 0
    assert not {"__getitem__", "__setitem__"} & (set(vars(torch.Tensor)) - own)  # no indexing slot left behind
    assert torch.tensor([[torch.tensor(2.0).cos(), 0.0]]).shape == (1, 2)  # 0-dim tensors are no sequences

    class FailsWhenCounted:  # the warm-up call works, the counted one raises inside the wrapped methods
        calls = 0

        def propose(self, frames):
            self.calls += 1
            if self.calls == 2:
                bool(frames.any())
                raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        _host_round_trips(FailsWhenCounted(), capture.frames([30]))
    assert {name: getattr(torch.Tensor, name) for name in originals} == originals
    assert torch.nonzero.__name__ == "nonzero"


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_main_refuses_cuda_without_a_gpu_and_bench_device_reads_the_setting(capsys, monkeypatch) -> None:
    from benchmarks._detector_setup import bench_device

    with pytest.raises(SystemExit) as info:
        harness.main(["--device", "cuda", "--list"])
    assert info.value.code == 2 and "--device cuda" in capsys.readouterr().err
    monkeypatch.setenv("LIMBTORCH_BENCH_DEVICE", "cpu")
    assert bench_device() == torch.device("cpu")
    for bad, match in (("cuda", "no CUDA device"), ("tpu", "'cpu' or 'cuda'")):
        monkeypatch.setenv("LIMBTORCH_BENCH_DEVICE", bad)
        with pytest.raises(ValueError, match=match):
            bench_device()
    monkeypatch.delenv("LIMBTORCH_BENCH_DEVICE")
    assert bench_device() == torch.device("cpu")
