"""Calibration I/O: limbtorch JSON, OpenCV FileStorage XML/YAML, EasyMocap, Middlebury; bad files; real data."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import limbtorch as lt
from limbtorch.cameras import CameraRig, look_at
from limbtorch.io import calibration as calib
from limbtorch.io import read_calibration, read_easymocap, read_middlebury_par, read_opencv_cameras, write_calibration
from tests.conftest import data_path

UTRECHT_SIZE = (486, 644)  # (H, W) of the Utrecht videos (README: 644 x 486)


def make_rig(names: tuple[str, ...] = ("cam_10", "cam_2", "side"), seed: int = 0) -> CameraRig:
    """A float64 rig of cameras on a circle looking at the origin, with strong distortion and mixed sizes."""
    g = torch.Generator().manual_seed(seed)
    v = len(names)
    angle = torch.arange(v, dtype=torch.float64) * 2 * math.pi / v + torch.rand(v, generator=g, dtype=torch.float64)
    eye = torch.stack([3 * angle.cos(), 3 * angle.sin(), 1.5 + torch.rand(v, generator=g, dtype=torch.float64)], -1)
    R, t = look_at(eye, torch.zeros_like(eye), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    K = torch.eye(3, dtype=torch.float64).repeat(v, 1, 1)
    K[:, 0, 0] = 500 + 50 * torch.rand(v, generator=g, dtype=torch.float64)
    K[:, 1, 1] = K[:, 0, 0] * 1.01
    K[:, 0, 2], K[:, 1, 2] = 320.3, 240.7
    dist = torch.tensor([-0.37, 0.2, 3e-4, -2e-5, -0.07], dtype=torch.float64).repeat(v, 1)
    dist = dist + 1e-3 * torch.rand(v, 5, generator=g, dtype=torch.float64)
    sizes = torch.tensor([[480, 640], [486, 644], [240, 320]][:v] + [[480, 640]] * max(0, v - 3))
    return CameraRig(K, dist, R, t, sizes, names)


def assert_rig_equal(a: CameraRig, b: CameraRig, atol: float = 0.0, names: bool = True) -> None:
    assert a.names == b.names or not names
    assert a.sizes == b.sizes
    for f in ("K", "dist", "R", "t"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=0, atol=atol)


def write_fs(path: Path, entries: dict) -> Path:
    """An OpenCV FileStorage file (XML or YAML by suffix) written by cv2 itself."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in entries.items():
        if isinstance(value, list) and value and isinstance(value[0], str):
            fs.startWriteStruct(key, cv2.FileNode_SEQ)
            for item in value:
                fs.write("", item)
            fs.endWriteStruct()
        else:
            fs.write(key, value)
    fs.release()
    return path


def write_opencv_cameras(tmp_path: Path, rig: CameraRig, suffix: str, *, matrix: bool = False,
                         scale: float = 1.0) -> list[Path]:
    """One cv2-written file per camera (Utrecht keys); translations multiplied by ``scale``."""
    paths = []
    for v, name in enumerate(rig.names):
        (tmp_path / name).mkdir(exist_ok=True)
        rot = rig.R[v].numpy() if matrix else cv2.Rodrigues(rig.R[v].numpy())[0]
        entries = {"CameraMatrix": rig.K[v].numpy(), "DistortionCoeffs": rig.dist[v].numpy()[None],
                   "Rotation": rot, "Translation": rig.t[v].numpy()[:, None] * scale}
        paths.append(write_fs(tmp_path / name / f"config{suffix}", entries))
    return paths


# ------------------------------------------------------------------------------------------- round trips
def test_json_round_trip_is_exact(tmp_path: Path) -> None:
    rig = make_rig()
    path = write_calibration(tmp_path / "calibration.json", rig)
    back = read_calibration(path)
    assert_rig_equal(back, rig)  # float64 repr round trip: bit-identical
    doc = json.loads(path.read_text())
    assert doc["format"] == "limbtorch-calibration" and doc["version"] == 1 and doc["units"] == "m"
    assert [c["name"] for c in doc["cameras"]] == ["cam_10", "cam_2", "side"]  # list order, not sorted keys
    assert back.dtype == torch.float64


def test_json_in_mm_is_converted(tmp_path: Path) -> None:
    rig = make_rig()
    path = write_calibration(tmp_path / "c.json", rig)
    doc = json.loads(path.read_text())
    doc["units"] = "mm"
    for cam in doc["cameras"]:
        cam["t"] = [1000 * x for x in cam["t"]]
    path.write_text(json.dumps(doc))
    assert_rig_equal(read_calibration(path), rig, atol=1e-12)
    with pytest.raises(ValueError, match="units"):
        read_calibration(path, units="m")  # the file says mm


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
@pytest.mark.parametrize("matrix", [False, True], ids=["rodrigues", "matrix"])
def test_opencv_written_by_cv2_reads_back(tmp_path: Path, suffix: str, matrix: bool) -> None:
    rig = make_rig()
    paths = write_opencv_cameras(tmp_path, rig, suffix, matrix=matrix, scale=1000.0)
    back = read_calibration(paths, units="mm", image_size=rig.sizes)
    # Rodrigues <-> matrix through cv2 and mm -> m: float64 rounding only
    assert_rig_equal(back, rig, atol=1e-12)


def test_opencv_single_file_and_names(tmp_path: Path) -> None:
    rig = make_rig().select([1])
    path = write_opencv_cameras(tmp_path, rig, ".yml")[0]
    back = read_calibration(path, image_size=rig.sizes[0])
    assert back.names == ("cam_2",)  # the parent folder's name
    assert_rig_equal(back, rig, atol=1e-12)
    named = read_opencv_cameras([path], image_size=rig.sizes[0], names=["left"])
    assert named.names == ("left",)


def test_opencv_image_size_in_file(tmp_path: Path) -> None:
    rig = make_rig().select([2])
    path = write_opencv_cameras(tmp_path, rig, ".yml")[0]
    entries = calib.read_filestorage(path) | {"image_width": 320, "image_height": 240}
    write_fs(path, entries)
    assert read_calibration(path).sizes == ((240, 320),)
    with pytest.raises(ValueError, match="image_size"):
        read_calibration(path, image_size=(480, 640))  # disagrees with the file


def test_rodrigues_and_matrix_must_agree(tmp_path: Path) -> None:
    rig = make_rig().select([0])
    rvec = cv2.Rodrigues(rig.R[0].numpy())[0]
    base = {"CameraMatrix": rig.K[0].numpy(), "DistortionCoeffs": rig.dist[0].numpy()[None],
            "TranslationVectors": rig.t[0].numpy()[:, None]}
    agree = write_fs(tmp_path / "agree.xml", base | {"RotationVectors": rvec, "RotationMatrix": rig.R[0].numpy()})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert_rig_equal(read_calibration(agree, image_size=rig.sizes[0]), rig, atol=1e-12, names=False)
    off = cv2.Rodrigues(rvec + np.array([[0.01], [0.0], [0.0]]))[0]  # ~0.01 rad away from the vector
    bad = write_fs(tmp_path / "bad.xml", base | {"RotationVectors": rvec, "RotationMatrix": off})
    with pytest.warns(UserWarning, match="disagree"):
        back = read_calibration(bad, image_size=rig.sizes[0])
    torch.testing.assert_close(back.R[0], torch.from_numpy(off), rtol=0, atol=1e-12)  # the matrix wins


def test_xml_fallback_parser_matches_cv2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rig = make_rig()
    paths = write_opencv_cameras(tmp_path, rig, ".xml", scale=1000.0)
    expected = read_calibration(paths, units="mm", image_size=rig.sizes)

    class Refuses:
        def __init__(self, *args: object) -> None:
            raise cv2.error("refused")

    monkeypatch.setattr(cv2, "FileStorage", Refuses)  # the global cv2 module, as the reader sees it
    assert_rig_equal(read_calibration(paths, units="mm", image_size=rig.sizes), expected, atol=1e-12)


@pytest.mark.parametrize("rotation_key", ["R", "Rot"])
def test_easymocap_round_trip(tmp_path: Path, rotation_key: str) -> None:
    rig = make_rig(("cam_10", "cam_2", "a"))
    names = list(rig.names)  # deliberately not sorted: cam_10 < cam_2 < a would reorder
    intri = {"names": names}
    extri = {"names": names}
    for v, n in enumerate(names):
        intri |= {f"K_{n}": rig.K[v].numpy(), f"dist_{n}": rig.dist[v].numpy()[None]}
        rot = cv2.Rodrigues(rig.R[v].numpy())[0] if rotation_key == "R" else rig.R[v].numpy()
        extri |= {f"{rotation_key}_{n}": rot, f"T_{n}": rig.t[v].numpy()[:, None]}
    write_fs(tmp_path / "intri.yml", intri)
    write_fs(tmp_path / "extri.yml", extri)
    back = read_calibration(tmp_path, image_size=rig.sizes)  # a folder with intri.yml + extri.yml
    assert back.names == ("cam_10", "cam_2", "a")
    assert_rig_equal(back, rig, atol=1e-12)
    assert_rig_equal(read_easymocap(tmp_path / "intri.yml", image_size=rig.sizes), rig, atol=1e-12)


def test_single_opencv_file_for_all_cameras(tmp_path: Path) -> None:
    rig = make_rig()
    entries: dict = {"names": list(rig.names)}
    for v, n in enumerate(rig.names):
        entries |= {f"K_{n}": rig.K[v].numpy(), f"dist_{n}": rig.dist[v].numpy()[None],
                    f"Rot_{n}": rig.R[v].numpy(), f"T_{n}": rig.t[v].numpy()[:, None] * 100}
    write_fs(tmp_path / "calibration.yml", entries)
    assert_rig_equal(read_calibration(tmp_path, units="cm", image_size=list(rig.sizes)), rig, atol=1e-12)


def test_read_calibration_folder_and_unknown_format(tmp_path: Path) -> None:
    rig = make_rig()
    write_calibration(tmp_path / "calibration.json", rig)
    assert_rig_equal(read_calibration(tmp_path), rig)
    (tmp_path / "cams.txt").write_text("hello")
    with pytest.raises(ValueError, match="format"):
        read_calibration(tmp_path / "cams.txt")
    with pytest.raises(FileNotFoundError, match="nothere"):
        read_calibration(tmp_path / "nothere.json")


# ------------------------------------------------------------------------------------------- bad input
def _good_entries(rig: CameraRig) -> dict:
    return {"CameraMatrix": rig.K[0].numpy(), "DistortionCoeffs": rig.dist[0].numpy()[None],
            "Rotation": cv2.Rodrigues(rig.R[0].numpy())[0], "Translation": rig.t[0].numpy()[:, None]}


def _rot_not_orthonormal(e: dict) -> dict:
    return e | {"Rotation": 1.01 * cv2.Rodrigues(e["Rotation"])[0]}


def _rot_reflection(e: dict) -> dict:
    return e | {"Rotation": -cv2.Rodrigues(e["Rotation"])[0]}


def _nan_translation(e: dict) -> dict:
    return e | {"Translation": np.array([[0.0], [np.nan], [1.0]])}


def _zero_focal(e: dict) -> dict:
    k = e["CameraMatrix"].copy()
    k[0, 0] = 0
    return e | {"CameraMatrix": k}


def _without(key: str):
    return lambda e: {k: v for k, v in e.items() if k != key}


BAD_FILES = {
    "missing_K": (_without("CameraMatrix"), "missing field CameraMatrix"),
    "missing_rotation": (_without("Rotation"), "missing field Rotation"),
    "missing_translation": (_without("Translation"), "missing field Translation"),
    "K_wrong_size": (lambda e: e | {"CameraMatrix": np.eye(2)}, r"CameraMatrix: expected shape \(3, 3\)"),
    "t_wrong_size": (lambda e: e | {"Translation": np.zeros((2, 1))}, r"Translation: expected shape \(3,\)"),
    "rotation_wrong_size": (lambda e: e | {"Rotation": np.zeros((2, 2))}, r"Rotation: expected shape"),
    "dist_wrong_size": (lambda e: e | {"DistortionCoeffs": np.zeros((1, 3))}, "dist: expected 4, 5, 8"),
    "nan": (_nan_translation, "Translation: expected finite values"),
    "not_orthonormal": (_rot_not_orthonormal, r"R: expected a rotation"),
    "reflection": (_rot_reflection, r"R: expected a rotation .*det = -1"),
    "zero_focal": (_zero_focal, "K: expected positive focal lengths"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_opencv_file_names_file_and_field(tmp_path: Path, case: str) -> None:
    edit, message = BAD_FILES[case]
    path = write_fs(tmp_path / "config.xml", edit(_good_entries(make_rig())))
    with pytest.raises(ValueError, match=message) as info:
        read_calibration(path, image_size=(480, 640))
    assert str(path) in str(info.value)


def test_bad_units_and_missing_image_size(tmp_path: Path) -> None:
    path = write_fs(tmp_path / "config.xml", _good_entries(make_rig()))
    with pytest.raises(ValueError, match=r"config.xml: units: expected one of \['cm', 'm', 'mm'\], got 'inch'"):
        read_calibration(path, units="inch", image_size=(480, 640))
    with pytest.raises(ValueError, match=r"config.xml: camera .*image_size: the file has no image size"):
        read_calibration(path)
    with pytest.raises(ValueError, match="image_size: expected positive"):
        read_calibration(path, image_size=(0, 640))
    with pytest.raises(ValueError, match=r"image_size: expected \(H, W\)"):
        read_calibration(path, image_size=(1, 2, 3))


@pytest.mark.parametrize("case", ["format", "version", "units", "missing", "nan", "size", "rotation", "focal",
                                  "not_json", "duplicate_names"])
def test_bad_json_names_file_and_field(tmp_path: Path, case: str) -> None:
    path = write_calibration(tmp_path / "c.json", make_rig())
    doc = json.loads(path.read_text())
    cam = doc["cameras"][1]
    edits = {
        "format": (lambda: doc.update(format="other"), "format: expected 'limbtorch-calibration'"),
        "version": (lambda: doc.update(version=7), "version: expected 1, got 7"),
        "units": (lambda: doc.update(units="ft"), "units: expected one of"),
        "missing": (lambda: cam.pop("K"), r"missing field cameras\[1\].K"),
        "nan": (lambda: cam.update(t=[0.0, float("nan"), 1.0]), r"cameras\[1\].t: expected finite"),
        "size": (lambda: cam.update(R=[[1.0, 0.0], [0.0, 1.0]]), r"cameras\[1\].R: expected shape \(3, 3\)"),
        "rotation": (lambda: cam.update(R=[[2.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]), "R: expected a rotation"),
        "focal": (lambda: cam["K"][1].__setitem__(1, -5.0), "K: expected positive focal lengths"),
        "not_json": (None, "not a readable JSON file"),
        "duplicate_names": (lambda: cam.update(name=doc["cameras"][0]["name"]), "names: expected 3 distinct"),
    }
    edit, message = edits[case]
    if edit is None:
        path.write_text("{not json")
    else:
        edit()
        path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=message) as info:
        read_calibration(path)
    assert str(path) in str(info.value)


def test_bad_easymocap_and_middlebury(tmp_path: Path) -> None:
    write_fs(tmp_path / "intri.yml", {"K_a": np.eye(3)})
    write_fs(tmp_path / "extri.yml", {"T_a": np.zeros((3, 1))})
    with pytest.raises(ValueError, match="intri.yml: missing field names"):
        read_calibration(tmp_path, image_size=(10, 10))
    write_fs(tmp_path / "intri.yml", {"names": ["a"], "K_a": np.eye(3)})
    with pytest.raises(ValueError, match="extri.yml: missing field R_a"):
        read_calibration(tmp_path, image_size=(10, 10))
    par = tmp_path / "x_par.txt"
    par.write_text("2\nimg.png " + " ".join(["1"] * 21) + "\n")
    with pytest.raises(ValueError, match="x_par.txt: count: the first line says 2 cameras, the file has 1"):
        read_calibration(par)
    par.write_text("1\nimg.png 1 2 3\n")
    with pytest.raises(ValueError, match="x_par.txt: line 2: expected a name and 21 numbers"):
        read_calibration(par)


# ------------------------------------------------------------------------------------------- real data
def test_middlebury_dino() -> None:
    path = data_path("middlebury_dino", "dinoSR_par.txt")
    rig = read_middlebury_par(path)
    assert rig.num_views == 16 and rig.sizes == ((480, 640),) * 16
    assert rig.names[0] == "dinoSR0001.png" and rig.names[-1] == "dinoSR0016.png"
    # README's tight bounding box: its centre is in front of every camera and projects inside most images
    centre = torch.tensor([[(-0.061897 + 0.010897) / 2, (-0.018874 + 0.068227) / 2, (-0.057845 + 0.015495) / 2]],
                          dtype=torch.float64)
    _, depth, valid = rig.project(centre)
    assert (depth > 0).all()
    assert valid.sum() >= 12  # README: the object is cut off in some views
    assert_rig_equal(read_calibration(path), rig)


def _utrecht_rig(folder: str) -> CameraRig:
    root = data_path("utrecht")
    paths = [root / folder / f"cam{i}" / "config.xml" for i in range(1, 5)]
    return read_calibration(paths, units="mm", image_size=UTRECHT_SIZE)


def test_utrecht_both_calibrations_load() -> None:
    main, alt = _utrecht_rig(""), _utrecht_rig("alt_calibration")
    assert main.names == alt.names == ("cam1", "cam2", "cam3", "cam4")
    assert main.sizes == ((486, 644),) * 4
    # config.xml cam1 Translation is (289.03, 1008.04, 5836.37) mm; k1 = -0.3687
    torch.testing.assert_close(main.t[0], torch.tensor([0.28902691777857865, 1.0080364772390549,
                                                        5.8363675632258164], dtype=torch.float64))
    assert abs(float(main.dist[0, 0]) + 0.3687) < 1e-4
    c_main, c_alt = main.centers, alt.centers  # (4, 3) metres
    # Measured: the two calibrations put the cameras 0.97-1.22 m apart, but along the same directions: alt is
    # ~0.79x the scale of config.xml (a different checkerboard square size?). After one global scale the
    # centres agree within 0.4 m; the rotations agree within 5 degrees.
    assert (torch.nn.functional.cosine_similarity(c_main, c_alt) > 0.99).all()
    scale = (c_main * c_alt).sum() / (c_main * c_main).sum()
    assert 0.7 < float(scale) < 0.9
    assert ((scale * c_main - c_alt).norm(dim=1) < 0.5).all()
    rel = main.R.transpose(1, 2) @ alt.R
    angle = torch.rad2deg(torch.arccos(((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert (angle < 5).all()


def test_write_calibration_refuses_names_it_could_not_read_back(tmp_path) -> None:
    # Found in review: JSON written under a .yml or .xml name, which read_calibration then refused.
    rig = make_rig()
    for name in ("c.yml", "c.xml", "c.yaml", "c"):
        with pytest.raises(ValueError, match="json"):
            write_calibration(tmp_path / name, rig)
    assert list(tmp_path.iterdir()) == []
    assert_rig_equal(read_calibration(write_calibration(tmp_path / "c.json", rig)), rig)


# ------------------------------------------------------------------------------------------- camera TOML
_POSE2SIM_TOML = """
[cam_left]
name = "cam_left"
size = [ 1920.0, 1080.0,]
matrix = [ [ 1500.5, 0.0, 960.2,], [ 0.0, 1498.0, 540.7,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.12, 0.05, 0.001, -0.0005,]
rotation = [ 0.1, -0.6, 0.05,]
translation = [ 0.3, -0.2, 3.5,]
fisheye = false

[cam_right]
name = "cam_right"
size = [ 1280, 720,]
matrix = [ [ 1000.0, 0.0, 640.0,], [ 0.0, 1000.0, 360.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0,]
rotation = [ -0.05, 0.7, 0.0,]
translation = [ -0.4, 0.1, 3.2,]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""


def test_camera_toml_round_trip_and_a_pose2sim_file(tmp_path: Path) -> None:
    rig = make_rig()
    rig = CameraRig(rig.K, rig.dist[:, :5], rig.R, rig.t, rig.image_size, rig.names)
    path = lt.io.write_camera_toml(tmp_path / "calibration.toml", rig)
    back = read_calibration(path)
    assert_rig_equal(back, rig, atol=1e-12)  # R through Rodrigues and back
    assert read_calibration(tmp_path).names == rig.names  # a folder holding calibration.toml
    pose2sim = tmp_path / "Calib_scene.toml"
    pose2sim.write_text(_POSE2SIM_TOML)
    cams = read_calibration(pose2sim)
    assert cams.names == ("cam_left", "cam_right") and cams.sizes == ((1080, 1920), (720, 1280))
    assert cams.dist.shape[-1] >= 4 and float(cams.K[0, 0, 2]) == 960.2
    # Projection equals OpenCV's with the same Rodrigues vector, translation and distortion.
    point = np.array([[0.2, -0.1, 0.4]])
    want = cv2.projectPoints(point, np.array([0.1, -0.6, 0.05]), np.array([0.3, -0.2, 3.5]),
                             np.array([[1500.5, 0.0, 960.2], [0.0, 1498.0, 540.7], [0.0, 0.0, 1.0]]),
                             np.array([-0.12, 0.05, 0.001, -0.0005]))[0].reshape(2)
    pixels, _, valid = cams.project(torch.tensor(point)[None])
    assert bool(valid[0, 0, 0]) and np.allclose(pixels[0, 0, 0].numpy(), want, atol=1e-6)


def test_camera_toml_refusals_and_unit_warning(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text(_POSE2SIM_TOML.replace("fisheye = false", "fisheye = true", 1))
    with pytest.raises(ValueError, match=r"\[cam_left\]: fisheye = true"):
        read_calibration(path)
    path.write_text(_POSE2SIM_TOML.replace('distortions = [ -0.12, 0.05, 0.001, -0.0005,]', 'distortions = [ 0.1,]'))
    with pytest.raises(ValueError, match="distortions: expected 4 or 5"):
        read_calibration(path)
    path.write_text(_POSE2SIM_TOML.replace("rotation = [ 0.1, -0.6, 0.05,]\n", "", 1))
    with pytest.raises(ValueError, match="missing field rotation"):
        read_calibration(path)
    path.write_text("[metadata]\nadjusted = false\n")
    with pytest.raises(ValueError, match="no camera tables"):
        read_calibration(path)
    path.write_text("not = [toml")
    with pytest.raises(ValueError, match="not a readable TOML"):
        read_calibration(path)
    mm = _POSE2SIM_TOML.replace("[ 0.3, -0.2, 3.5,]", "[ 300.0, -200.0, 3500.0,]").replace(
        "[ -0.4, 0.1, 3.2,]", "[ -400.0, 100.0, 3200.0,]")
    path.write_text(mm)
    with pytest.warns(UserWarning, match="millimetres"):
        read_calibration(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rig = read_calibration(path, units="mm")
    assert abs(float(rig.t[0, 2]) - 3.5) < 1e-12


# ------------------------------------------------------------------------ Panoptic, Qualisys, EasyMocap write
def _points_in_view(rig: CameraRig) -> np.ndarray:
    """(N, 3) metres: points around the origin, in front of every camera of ``make_rig``."""
    g = np.random.default_rng(3)
    return g.uniform(-0.6, 0.6, (40, 3)) + np.array([0.0, 0.0, 0.9])


def _assert_projects_like_cv2(rig: CameraRig, points_m: np.ndarray, own: list[tuple], unit: float) -> None:
    """``rig`` projects ``points_m`` as ``cv2.projectPoints`` does with each camera's own file numbers
    ``(rvec, tvec in file units, K, dist)``, points given in file units (metres / ``unit``), to 0.05 px."""
    pixels, _, valid = rig.project(torch.tensor(points_m)[None], within_image=False)  # (1, V, N, 2)
    assert bool(valid.all())
    for v, (rvec, tvec, K, dist) in enumerate(own):
        want = cv2.projectPoints(points_m / unit, rvec, tvec, K, dist)[0].reshape(-1, 2)
        assert np.abs(pixels[0, v].numpy() - want).max() <= 0.05


def test_panoptic_json_projects_like_opencv_and_picks_cameras(tmp_path: Path) -> None:
    rig = make_rig(("00_03", "00_16", "50_01"))
    cams, own = [], []
    for v, name in enumerate(rig.names):
        K, dist, R = rig.K[v].numpy(), rig.dist[v].numpy(), rig.R[v].numpy()
        t_cm = rig.t[v].numpy() * 100
        h, w = rig.sizes[v]
        cams.append({"name": name, "type": "kinect-color" if name.startswith("50") else "hd", "resolution": [w, h],
                     "panel": 0, "node": v, "K": K.tolist(), "distCoef": dist.tolist(), "R": R.tolist(),
                     "t": t_cm.reshape(3, 1).tolist()})
        own.append((cv2.Rodrigues(R)[0], t_cm, K, dist))
    path = tmp_path / "calibration_171204_pose1.json"
    path.write_text(json.dumps({"calibDataSource": "171204_calib", "cameras": cams}))
    every = read_calibration(path)  # centimetres, the dome's unit, by default
    assert every.names == rig.names and every.sizes == rig.sizes
    _assert_projects_like_cv2(every, _points_in_view(rig), own, unit=0.01)
    hd = calib.read_panoptic_json(path, camera_type="hd")
    assert hd.names == ("00_03", "00_16")
    picked = calib.read_panoptic_json(path, cameras=["50_01", "00_03"])
    assert picked.names == ("50_01", "00_03")
    with pytest.raises(ValueError, match=r"cameras: .* has no cameras \['00_99'\]"):
        calib.read_panoptic_json(path, cameras=["00_99"])
    with pytest.raises(ValueError, match="camera_type: .* no cameras of type 'vga'"):
        calib.read_panoptic_json(path, camera_type="vga")
    del cams[1]["distCoef"]
    cams[1]["K"] = cams[0]["K"]
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"cameras": [cams[0], {k: v for k, v in cams[2].items() if k != "R"}]}))
    with pytest.raises(ValueError, match="camera '50_01': missing field R"):
        read_calibration(broken)
    with pytest.warns(UserWarning, match="likely in a smaller unit"):  # centimetres read as metres: 
        calib.read_panoptic_json(path, units="m")


def _qca_camera(K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray, size: tuple[int, int], serial: str,
                resolution: int, left: int, top: int) -> str:
    """One <camera> element whose Pose2Sim conversion is the OpenCV camera (K, dist, R, t metres, size (H, W))."""
    s = 1080 / resolution
    rotation = np.diag([1.0, -1.0, -1.0]) @ R  # QTM's camera axes
    position_mm = -R.T @ t * 1000
    h, w = size
    r = " ".join(f'r{i + 1}{j + 1}="{rotation[i, j]}"' for i in range(3) for j in range(3))
    return (f'<camera active="1" avg-residual="0.3" serial="{serial}" model="Miqus Video" '
            f'video_resolution="{resolution}p">'
            f'<fov_marker left="0" top="0" right="1919" bottom="1087"/>'
            f'<fov_video left="{left}" top="{top}" right="{w * s + left - 1}" bottom="{h * s + top - 1}"/>'
            f'<transform x="{position_mm[0]}" y="{position_mm[1]}" z="{position_mm[2]}" {r}/>'
            f'<intrinsic focalLengthU="{K[0, 0] * 64 * s}" focalLengthV="{K[1, 1] * 64 * s}" '
            f'centerPointU="{(K[0, 2] * s + left) * 64}" centerPointV="{(K[1, 2] * s + top) * 64}" skew="0" '
            f'radialDistortion1="{dist[0] * 64}" radialDistortion2="{dist[1] * 64}" radialDistortion3="0" '
            f'tangentalDistortion1="{dist[2] * 64}" tangentalDistortion2="{dist[3] * 64}"/></camera>')


def test_qualisys_qca_projects_like_opencv(tmp_path: Path) -> None:
    rig = make_rig(("a", "b", "c"))
    serials, resolutions = ("10", "9", "100"), (1080, 720, 540)
    cams, own = [], {}
    for v in range(3):
        K, dist, R, t = (rig.K[v].numpy(), rig.dist[v].numpy()[:4].copy(), rig.R[v].numpy(), rig.t[v].numpy())
        cams.append(_qca_camera(K, dist, R, t, rig.sizes[v], serials[v], resolutions[v], left=8 * v, top=4 * v))
        own[serials[v]] = (cv2.Rodrigues(R)[0], t * 1000, K, dist)
    marker_only = ('<camera serial="5" model="Miqus M3" avg-residual="0.2"><fov_video left="0" top="0" right="1" '
                   'bottom="1"/></camera>')
    path = tmp_path / "Calib.qca.txt"
    path.write_text('<?xml version="1.0" encoding="UTF-8"?><calibration source="test" type="regular">'
                    f'<cameras>{marker_only}{"".join(cams)}</cameras></calibration>')
    back = read_calibration(path)
    assert back.names == ("9", "10", "100")  # video cameras only, in natural order of their serials
    assert back.sizes == tuple(rig.sizes[serials.index(n)] for n in back.names)
    _assert_projects_like_cv2(back, _points_in_view(rig), [own[n] for n in back.names], unit=1e-3)
    with pytest.raises(ValueError, match="states millimetres"):
        read_calibration(path, units="m")
    path.write_text(path.read_text().replace(' focalLengthV=', ' focalLengthW='))
    with pytest.raises(ValueError, match="missing attribute focalLengthV of <intrinsic>"):
        read_calibration(path)
    path.write_text("<calibration><cameras>" + marker_only + "</cameras></calibration>")
    with pytest.raises(ValueError, match="no video cameras"):
        read_calibration(path)


def test_easymocap_write_read_round_trip(tmp_path: Path) -> None:
    rig = make_rig()
    intri, extri = calib.write_easymocap(tmp_path / "calib", rig)
    assert (intri.name, extri.name) == ("intri.yml", "extri.yml")
    back = read_calibration(tmp_path / "calib")
    assert_rig_equal(back, rig, atol=1e-9)  # sizes through H_/W_, R through Rot_ (exact) and R_ (Rodrigues)
    fs = cv2.FileStorage(str(extri), cv2.FILE_STORAGE_READ)  # as EasyMocap reads it
    assert [fs.getNode("names").at(i).string() for i in range(3)] == list(rig.names)
    assert np.allclose(cv2.Rodrigues(fs.getNode("R_cam_2").mat())[0], rig.R[1].numpy(), atol=1e-9)
    fi = cv2.FileStorage(str(intri), cv2.FILE_STORAGE_READ)
    own = [(fs.getNode(f"R_{n}").mat(), fs.getNode(f"T_{n}").mat(), fi.getNode(f"K_{n}").mat(),
            fi.getNode(f"dist_{n}").mat()) for n in rig.names]  # the files' own numbers
    _assert_projects_like_cv2(back, _points_in_view(rig), own, unit=1.0)
    with pytest.raises(ValueError, match="got the file"):
        calib.write_easymocap(intri, rig)


def test_spread_warning_for_formats_without_units(tmp_path: Path) -> None:
    rig = make_rig()
    paths = write_opencv_cameras(tmp_path, rig, ".yml", scale=1000.0)  # millimetres read as metres
    with pytest.warns(UserWarning, match="cameras are .* m apart: the file is likely in a smaller unit"):
        read_opencv_cameras(paths, image_size=rig.sizes)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_opencv_cameras(paths, units="mm", image_size=rig.sizes)
