"""Tests for limbtorch.io.model: detector files (safetensors) written and read, and the files refused."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import limbtorch as lt
from limbtorch.io.model import load_model, save_model
from limbtorch.models import LimbModels
from tests.conftest import SMALL_TRAIN as _TRAIN


def test_save_model_load_model_round_trip_the_parts(detector, tmp_path):
    path = tmp_path / "parts.safetensors"
    save_model(path, detector.config, detector.rig, detector.background, detector.models)
    config, rig, background, models = load_model(path)
    assert config == detector.config and rig.names == detector.rig.names and isinstance(models, LimbModels)
    assert torch.equal(rig.K, detector.rig.K) and torch.equal(background.means, detector.background.means)
    for a, b in zip(models.appearance, detector.models.appearance, strict=True):
        assert torch.equal(a.basis, b.basis) and torch.equal(a.rho, b.rho)
    for a, b in zip(models.poses, detector.models.poses, strict=True):
        assert torch.equal(a.coefficients, b.coefficients) and torch.equal(a.frame, b.frame)
    assert torch.equal(models.boxes, detector.models.boxes) and torch.equal(models.extents, detector.models.extents)
    save_model(path, detector.config, detector.rig, None, detector.models)  # no background model
    assert load_model(path)[2] is None


def test_save_load_identical_and_refusals(capture, detector, tmp_path):
    path = tmp_path / "model.safetensors"
    detector.save(path)
    loaded = lt.Detector.load(path)
    frames = capture.frames([_TRAIN + 1])
    a, b = detector.propose(frames), loaded.propose(frames)
    for field in ("position", "axis", "rotation", "log_ratio", "train_index", "valid"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
    # Newer format version
    tensors = load_file(str(path))
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
    newer = tmp_path / "newer.safetensors"
    save_file(tensors, str(newer), metadata={**meta, "format_version": "99"})
    with pytest.raises(ValueError, match="newer.safetensors.*newer"):
        lt.Detector.load(newer)
    # Truncated
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match="cut.safetensors"):
        lt.Detector.load(cut)
    # Foreign safetensors file
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="foreign.safetensors.*not a limbtorch"):
        lt.Detector.load(foreign)
    # Missing tensor
    partial = tmp_path / "partial.safetensors"
    save_file({k: v for k, v in tensors.items() if not k.startswith("pose.head")}, str(partial), metadata=meta)
    with pytest.raises(ValueError, match="partial.safetensors"):
        lt.Detector.load(partial)
    assert json.loads(meta["limbs"]) == list(detector.limbs)


def test_load_checks_device_and_version(detector, tmp_path):
    path = tmp_path / "m.safetensors"
    detector.save(path)
    for device in ("banana", 3.5):
        with pytest.raises(ValueError, match="device"):
            lt.Detector.load(path, device=device)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device"):  # had been a bare AssertionError from torch
            lt.Detector.load(path, device="cuda")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    for version in ("0", "-5"):
        save_file(load_file(path), str(tmp_path / "v.safetensors"), metadata={**meta, "format_version": version})
        with pytest.raises(ValueError, match="format_version"):  # had loaded
            lt.Detector.load(tmp_path / "v.safetensors")


def test_inconsistent_model_files_are_refused(detector, tmp_path):
    path = tmp_path / "nested" / "m.safetensors"
    detector.save(path)  # the folder is made, as Capture.save and propose do
    tensors, meta = load_file(path), None
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    for change in ({"limbs.boxes": tensors["limbs.boxes"][:3]},
                   {"limbs.boxes": tensors["limbs.boxes"].clone().fill_(math.nan)}):
        save_file({**tensors, **change}, str(tmp_path / "bad.safetensors"), metadata=meta)
        with pytest.raises(ValueError, match="bad.safetensors"):  # had loaded, then proposed for 4 of 7 limbs
            lt.Detector.load(tmp_path / "bad.safetensors")


def test_view_models_round_trip_and_older_files_read_as_the_composite(capture, detector, tmp_path):
    path = tmp_path / "model.safetensors"
    detector.save(path)
    loaded = lt.Detector.load(path)
    assert loaded.config.appearance == "views"
    for a, b in zip(loaded.models.view_appearance, detector.models.view_appearance, strict=True):
        assert torch.equal(a.basis, b.basis) and torch.equal(a.mean, b.mean)
    for a, b in zip(loaded.models.view_poses, detector.models.view_poses, strict=True):
        assert torch.equal(a.rotation, b.rotation) and torch.equal(a.coefficients, b.coefficients)
    # A file written before the single-view models (format 2): no view tensors, no "appearance" in its config.
    tensors = {k: v for k, v in load_file(path).items()
               if not k.startswith(("view_appearance.", "view_background.", "view_pose."))}
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    del config["appearance"]
    older = tmp_path / "older.safetensors"
    save_file(tensors, str(older), metadata={**meta, "config": json.dumps(config), "format_version": "2"})
    old = lt.Detector.load(older)
    assert old.config.appearance == "composite" and old.models.view_ratio is None
    frames = capture.frames([_TRAIN + 1])
    # the older file has no single-view pose tables, so its left/right rule has no head pose to go by: the same
    # detector without the rule (sides="any") is what it must match
    composite = detector.with_config(appearance="composite", sides="any").propose(frames)
    assert torch.equal(old.propose(frames).log_ratio, composite.log_ratio)
    with pytest.raises(ValueError, match="appearance='views' needs single-view models"):
        old.with_config(appearance="views")


def test_files_before_the_silhouette_channel_read_without_it(capture, detector, silhouette_detector, tmp_path):
    plain = detector
    path = tmp_path / "plain.safetensors"
    plain.save(path)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    del config["silhouette_channel"]  # a format-3 file: crops of the images alone
    older = tmp_path / "older.safetensors"
    save_file(load_file(path), str(older), metadata={**meta, "config": json.dumps(config), "format_version": "3"})
    old = lt.Detector.load(older)
    assert not old.config.silhouette_channel and lt.Detector.load(path).config == plain.config
    frames = capture.frames([_TRAIN + 1])
    assert torch.equal(old.propose(frames).log_ratio, plain.propose(frames).log_ratio)
    # the silhouette channel doubles each view's crop: models and config that disagree are refused, not misread
    with pytest.raises(ValueError, match="silhouette_channel=True"):
        lt.Detector(replace(plain.config, silhouette_channel=True), plain.rig, plain.background, plain.models)
    assert silhouette_detector.models.view_appearance[0].dim == 2 * plain.models.view_appearance[0].dim
    path = tmp_path / "channel.safetensors"
    silhouette_detector.save(path)
    loaded = lt.Detector.load(path)
    assert loaded.config.silhouette_channel and torch.equal(loaded.propose(frames).log_ratio,
                                                            silhouette_detector.propose(frames).log_ratio)


def test_files_before_the_turned_training_crops_read_without_them(detector, tmp_path):
    path = tmp_path / "now.safetensors"
    detector.save(path)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    assert config["train_turns_deg"] == list(detector.config.train_turns_deg) != []
    del config["train_turns_deg"]  # a file fitted before limbtorch turned training crops
    older = tmp_path / "older.safetensors"
    save_file(load_file(path), str(older), metadata={**meta, "config": json.dumps(config)})
    assert lt.Detector.load(older).config.train_turns_deg == ()
    assert lt.Detector.load(path).config == detector.config


def test_limb_lengths_round_trip_and_older_files_derive_them(detector, tmp_path):
    path = tmp_path / "model.safetensors"
    detector.save(path)
    lengths = lt.Detector.load(path).limb_lengths
    assert torch.equal(lengths, detector.models.length) and bool((lengths > 0.2).all() and (lengths < 0.6).all())
    tensors = {k: v for k, v in load_file(path).items() if k != "limbs.length"}  # written before lengths were kept
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    older = tmp_path / "older.safetensors"
    save_file(tensors, str(older), metadata=meta)
    old = lt.Detector.load(older)
    assert old.models.length is None
    torch.testing.assert_close(old.limb_lengths, lengths)  # the crop side over crop_scale: the same median


def test_the_axis_clearance_round_trips_and_older_files_have_none(capture, detector, tmp_path):
    # Format 5 stores each limb's learned clearance from the person's axis (search.inner); a format-4 file has none,
    # and proposes as off_axis=False does.
    path = tmp_path / "model.safetensors"
    detector.save(path)
    loaded = lt.Detector.load(path)
    assert torch.equal(loaded.models.search.inner, detector.models.search.inner)
    tensors = load_file(path)
    del tensors["search.inner"]
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    older = tmp_path / "older.safetensors"
    save_file(tensors, str(older), metadata={**meta, "format_version": "4"})
    old = lt.Detector.load(older)
    assert old.models.search.inner is None
    frames = capture.frames([_TRAIN + 2])
    off = detector.with_config(off_axis=False).propose(frames)
    assert torch.equal(old.propose(frames).position, off.position)
    assert not torch.equal(detector.propose(frames).position, off.position)  # the clearance drops candidates here
    with pytest.raises(TypeError, match="off_axis"):
        detector.with_config(off_axis=1)


def test_a_file_saved_before_the_support_rule_loads_with_it(capture, detector, tmp_path):
    # Configs written before support_m and support_temperature existed have neither key: the defaults apply.
    path = tmp_path / "model.safetensors"
    detector.save(path)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    config = json.loads(meta["config"])
    for key in ("support_m", "support_temperature"):
        del config[key]
    older = tmp_path / "older.safetensors"
    save_file(load_file(path), str(older), metadata={**meta, "config": json.dumps(config)})
    old = lt.Detector.load(older)
    assert old.config.support_m == 0.1 and old.config.support_temperature == 20.0
    frames = capture.frames([_TRAIN + 2])
    assert torch.equal(old.propose(frames).position, detector.propose(frames).position)
