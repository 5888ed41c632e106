"""Exports of proposals (limbtorch.io.export): joints from the best proposals; TRC read back with pandas, JSON with
json, C3D with the c3d package that wrote it; frames and joints without a valid proposal written as missing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from limbtorch import body
from limbtorch.cli import main
from limbtorch.io import export

pd = pytest.importorskip("pandas", reason="pandas reads the TRC back (pip install -e '.[dev]')")

LIMBS = body.PAPER_LIMB_NAMES
FRAMES = np.array([10, 11, 13])  # frame 12 was not proposed on


def _truth() -> np.ndarray:
    """(3, J, 3) joints of a standing person, shifted each frame, float64 metres."""
    standing = body.standing_joints(1.8, dtype=torch.float64).numpy()
    return np.stack([standing + np.array([0.1 * f, -0.05 * f, 0.0]) for f in range(3)])


def _proposals_file(tmp_path: Path, fps: float | None = 50.0) -> tuple[Path, np.ndarray]:
    """A proposals .npz whose best proposals are the true limbs (K = 2, the second a decoy), and the truth with
    what the export must leave missing as NaN: frame 11 has no valid proposal; in frame 13 the left lower arm has
    none (its wrist is missing, its elbow still comes from the upper arm)."""
    truth = _truth()
    ends = body.limb_endpoints(torch.tensor(truth), LIMBS).numpy()  # (3, L, 2, 3)
    centre, axis = ends.mean(2), ends[:, :, 1] - ends[:, :, 0]
    lengths = np.linalg.norm(axis, axis=-1)[0]  # (L,): the same person every frame
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    position = np.stack([centre, centre + 0.3], 2)  # (3, L, 2, 3)
    valid = np.ones((3, len(LIMBS), 2), bool)
    valid[1] = False
    valid[2, LIMBS.index("left_lower_arm")] = False
    arrays = {"position": position.astype(np.float32), "axis": np.stack([axis, axis], 2).astype(np.float32),
              "rotation": np.zeros((3, len(LIMBS), 2, 3, 3), np.float32),
              "log_ratio": np.where(valid, 1.0, -np.inf).astype(np.float32),
              "train_index": np.zeros((3, len(LIMBS), 2), np.int64), "valid": valid, "frames": FRAMES,
              "limbs": np.asarray(LIMBS), "limb_length_m": lengths}
    if fps is not None:
        arrays["fps"] = np.asarray(fps)
    path = tmp_path / "props.npz"
    np.savez(path, **arrays)
    want = truth.copy()
    want[1] = np.nan
    want[2, body.JOINT_NAMES.index("left_wrist")] = np.nan
    return path, want


def _expected_rows(want: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """(4, M, 3): frames 10..13 of the exported joints (frame 12 all missing)."""
    idx = [body.JOINT_NAMES.index(n) for n in names]
    return np.stack([want[0][idx], want[1][idx], np.full((len(idx), 3), np.nan), want[2][idx]])


def test_joints_are_the_best_proposals_end_points(tmp_path):
    path, want = _proposals_file(tmp_path)
    a = export.read_proposals(path)
    joints = export.joints_from_proposals(a["position"], a["axis"], a["valid"], a["frames"], LIMBS,
                                          a["limb_length_m"], 50.0)
    assert joints.names == ("head_top", "neck", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                            "left_wrist", "right_wrist", "left_knee", "right_knee", "left_ankle", "right_ankle")
    assert joints.frames.tolist() == [10, 11, 12, 13]
    np.testing.assert_allclose(joints.positions, _expected_rows(want, joints.names), atol=1e-6)


def test_trc_reads_back_with_pandas(tmp_path):
    path, want = _proposals_file(tmp_path)
    out = tmp_path / "walk.trc"
    assert main(["export", str(path), "-o", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0].split("\t")[:2] == ["PathFileType", "4"]
    header = pd.read_csv(out, sep="\t", skiprows=1, nrows=1)
    assert header["NumFrames"][0] == 4 and header["NumMarkers"][0] == 12 and header["Units"][0] == "m"
    assert header["DataRate"][0] == 50 and header["OrigDataStartFrame"][0] == 11
    markers = [m for m in lines[3].split("\t")[2:] if m]
    data = pd.read_csv(out, sep="\t", skiprows=5, header=None)
    assert data.shape == (4, 2 + 3 * len(markers))
    assert data[0].tolist() == [11, 12, 13, 14] and np.allclose(data[1], [0.2, 0.22, 0.24, 0.26])
    got = data.iloc[:, 2:].to_numpy().reshape(4, len(markers), 3)
    expected = _expected_rows(want, tuple(markers))[..., [1, 2, 0]]  # OpenSim's y up
    np.testing.assert_allclose(got, expected, atol=2e-6)
    assert np.isnan(got[1]).all() and np.isnan(got[2]).all() and np.isnan(got[3, markers.index("left_wrist")]).all()
    assert main(["export", str(path), "-o", str(tmp_path / "z.trc"), "--up", "z"]) == 0
    z = pd.read_csv(tmp_path / "z.trc", sep="\t", skiprows=5, header=None).iloc[:, 2:].to_numpy()
    np.testing.assert_allclose(z.reshape(4, -1, 3), _expected_rows(want, tuple(markers)), atol=2e-6)


def test_json_reads_back_in_keypoints3d_form(tmp_path):
    path, want = _proposals_file(tmp_path)
    out = tmp_path / "keypoints3d"
    assert main(["export", str(path), "-o", str(out), "--format", "json"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["000010.json", "000011.json", "000012.json", "000013.json"]
    assert json.loads((out / "000011.json").read_text()) == []  # no valid proposal: no person
    people = json.loads((out / "000013.json").read_text())
    points = people[0]["keypoints3d"]
    assert people[0]["id"] == 0 and len(points) == len(body.JOINT_NAMES)
    for name, row in zip(body.JOINT_NAMES, points, strict=True):
        if name in ("nose", "pelvis", "left_hip", "right_hip", "left_wrist"):  # no limb / no valid proposal
            assert row == [None, None, None, 0.0]
        else:
            np.testing.assert_allclose(row[:3], want[2, body.JOINT_NAMES.index(name)], atol=2e-6)
            assert row[3] == 1.0
    with pytest.raises(FileExistsError):
        export.export_proposals(path, out)


@pytest.mark.filterwarnings("ignore:No analog data found")
def test_c3d_reads_back_with_the_library_that_wrote_it(tmp_path):
    c3d = pytest.importorskip("c3d", reason="the C3D export's extra: pip install 'limbtorch[export]'")
    path, want = _proposals_file(tmp_path)
    out = tmp_path / "walk.c3d"
    assert main(["export", str(path), "-o", str(out)]) == 0
    with open(out, "rb") as handle:
        reader = c3d.Reader(handle)
        labels = [str(s).strip() for s in reader.point_labels]
        assert reader.point_rate == 50.0 and reader.get("POINT:UNITS").string_value.strip() == "mm"
        frames = list(reader.read_frames())
    assert [f[0] for f in frames] == [11, 12, 13, 14] and labels[:2] == ["head_top", "neck"]
    expected = _expected_rows(want, tuple(labels)) * 1000.0
    for (_, points, _), rows in zip(frames, expected, strict=True):
        missing = np.isnan(rows).any(-1)
        assert (points[missing, 3] == -1).all()  # C3D's missing point, not a point at the origin
        np.testing.assert_allclose(points[~missing, :3], rows[~missing], atol=0.01)


def test_export_bad_input(tmp_path, capsys):
    path, _ = _proposals_file(tmp_path, fps=None)
    assert main(["export", str(path), "-o", str(tmp_path / "a.trc")]) == 1
    assert "--fps" in capsys.readouterr().err and not (tmp_path / "a.trc").exists()
    assert main(["export", str(path), "-o", str(tmp_path / "a.trc"), "--fps", "25"]) == 0
    assert main(["export", str(path), "-o", str(path)]) == 1
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable proposals"):
        export.read_proposals(tmp_path / "junk.npz")
    with pytest.raises(ValueError, match="format: expected one of"):
        export.export_proposals(path, tmp_path / "x.trc", format="fbx", fps=25.0)
