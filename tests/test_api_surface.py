"""The public API: the top-level ``__all__`` equals the snapshot checked into tests/api_surface.json."""

from __future__ import annotations

import json
from pathlib import Path

import limbtorch as lt


def test_top_level_all_matches_snapshot():
    snapshot = json.loads((Path(__file__).parent / "api_surface.json").read_text())
    assert sorted(lt.__all__) == snapshot, "update tests/api_surface.json on purpose when the public API changes"
    for name in lt.__all__:
        assert hasattr(lt, name), name


def test_design_names_exist():
    # DESIGN.md's API tour.
    assert callable(lt.synthetic.make_capture) and callable(lt.Capture.open) and callable(lt.Capture.from_files)
    assert callable(lt.Detector.fit) and callable(lt.Detector.load) and callable(lt.BackgroundModel.fit)
    for method in ("propose", "save", "with_background", "score"):
        assert callable(getattr(lt.Detector, method)), method
    for field in ("position", "axis", "rotation", "log_ratio", "valid", "limbs"):
        assert field in lt.Proposals.__dataclass_fields__, field
