"""examples/tracker_init.py --quick: proposals initialise the loose-limbed tracker better than none (Fig. 4)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tracker_init.py"


@pytest.mark.slow
def test_tracker_example_quick_orders_the_settings(tmp_path):
    spec = importlib.util.spec_from_file_location("tracker_init", EXAMPLE)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    # Fits a small detector into tmp_path (no cache), runs the four settings, writes plot and tables.
    code = example.main(["--quick", "--output", str(tmp_path / "out"), "--model", str(tmp_path / "det.safetensors")])
    assert code == 0
    out = tmp_path / "out"
    assert (out / "tracker_init.png").stat().st_size > 10_000
    assert "| all seven limbs |" in (out / "tracker_init.md").read_text()
    result = json.loads((out / "tracker_init.json").read_text())
    final = {row["setting"]: row["final_mm"] for row in result["rows"]}
    assert list(final) == ["no proposals", "head", "head + calves", "all seven limbs"]
    assert final["all seven limbs"] < final["no proposals"], final
    errors = result["error_mm"]  # (I, settings): the error with all proposals falls from its first iteration
    assert errors[-1][3] < errors[0][3]
