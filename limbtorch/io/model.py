"""Detector model files: one .safetensors file, every tensor flat, config and versions in its string metadata.

No pickle: a model file from a stranger cannot run code. Foreign, truncated and newer-format files raise a
``ValueError`` naming the path.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor

from limbtorch._version import __version__
from limbtorch.cameras import CameraRig
from limbtorch.eigen import EigenModel
from limbtorch.io._atomic import atomic_file
from limbtorch.models import DetectorConfig, LimbModels
from limbtorch.person import PersonSearch
from limbtorch.pose import PoseTable
from limbtorch.silhouette import BackgroundModel

__all__ = ["FORMAT", "FORMAT_VERSION", "load_model", "save_model"]

FORMAT = "limbtorch-detector"
FORMAT_VERSION = 9  # 9: config.crop_shift, config.shifted_parts (older files read as 0: crops at the centres, which an
# older limbtorch would assume of a newer file); 8: config.joint_sigma_m, config.silhouette_cost; 7: config.elbow_deg
# (older files read with their defaults); 6: the turned training crops (config.train_turns_deg; older files have none);
# 5: each limb's clearance from the person's axis (search.inner; older files have none); 4: the crops' silhouette
# channel (config.silhouette_channel; older files read as False); 3: single-view models (view_appearance.<limb>,
# view_background.<limb>; older files read as appearance="composite"); 2: the person-relative search (search.*; format 1
# reads as search="world")


def _flatten(prefix: str, state: dict[str, Tensor]) -> dict[str, Tensor]:
    return {f"{prefix}.{k}": v.detach().contiguous().cpu() for k, v in state.items()}


def _section(tensors: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    head = prefix + "."
    return {k[len(head):]: v for k, v in tensors.items() if k.startswith(head)}


def save_model(path: str | Path, config: DetectorConfig, rig: CameraRig, background: BackgroundModel | None,
               models: LimbModels) -> None:
    """Write a fitted detector's parts to ``path`` atomically (a temporary file renamed into place)."""
    tensors = {**_flatten("rig", rig.state_dict()),
               "limbs.boxes": models.boxes.contiguous().cpu(), "limbs.extents": models.extents.contiguous().cpu()}
    if background is not None:
        tensors.update(_flatten("background", background.state_dict()))
    if models.length is not None:
        tensors["limbs.length"] = models.length.contiguous().cpu()
    if models.search is not None:
        search = {"regions": models.search.regions, "volume": models.search.volume}
        tensors.update(_flatten("search", search if models.search.inner is None else
                                {**search, "inner": models.search.inner}))
    for i, name in enumerate(config.limbs):
        tensors.update(_flatten(f"appearance.{name}", models.appearance[i].state_dict()))
        tensors.update(_flatten(f"background_model.{name}", models.background[i].state_dict()))
        tensors.update(_flatten(f"pose.{name}", models.poses[i].state_dict()))
        if models.view_appearance is not None:
            tensors.update(_flatten(f"view_appearance.{name}", models.view_appearance[i].state_dict()))
            tensors.update(_flatten(f"view_background.{name}", models.view_background[i].state_dict()))  # type: ignore
        if models.view_poses is not None:
            tensors.update(_flatten(f"view_pose.{name}", models.view_poses[i].state_dict()))
    metadata = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "limbtorch_version": __version__,
                "config": config.to_json(), "limbs": json.dumps(list(config.limbs)),
                "has_background": json.dumps(background is not None)}
    if models.search is not None:
        metadata["search_up_axis"] = str(models.search.up_axis)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        save_file(tensors, tmp, metadata=metadata)


def _read(path: Path) -> tuple[dict[str, Tensor], dict[str, str]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: not a readable safetensors model file ({err})") from err
    return tensors, metadata


def load_model(path: str | Path, device: torch.device | str | None = None
               ) -> tuple[DetectorConfig, CameraRig, BackgroundModel | None, LimbModels]:
    """Read the parts written by ``save_model``: config, rig, background model (or None) and limb models, on
    ``device`` (default: as stored, the CPU)."""
    path = Path(path)
    if device is not None:
        try:
            device = torch.device(device)
        except (RuntimeError, TypeError) as err:
            raise ValueError(f"device: expected a torch device such as 'cpu' or 'cuda:0', got {device!r}") from err
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"device: {device} asked for, but this torch has no CUDA device available")
    tensors, meta = _read(path)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a limbtorch detector file (format {meta.get('format')!r})")
    try:
        version = int(meta.get("format_version", ""))
    except ValueError as err:
        raise ValueError(f"{path}: unreadable format_version {meta.get('format_version')!r}") from err
    if version < 1:
        raise ValueError(f"{path}: unreadable format_version {version} (versions start at 1)")
    if version > FORMAT_VERSION:
        raise ValueError(f"{path}: format version {version} is newer than this limbtorch reads ({FORMAT_VERSION}); "
                         f"upgrade limbtorch (file written by limbtorch {meta.get('limbtorch_version')})")
    try:
        config = DetectorConfig.from_json(meta["config"])
        if "search" not in json.loads(meta["config"]):  # format 1: the paper's world boxes were all there was
            config = replace(config, search="world")
        if "appearance" not in json.loads(meta["config"]):  # formats 1-2: the paper's composite only
            config = replace(config, appearance="composite")
        if "silhouette_channel" not in json.loads(meta["config"]):  # formats 1-3: crops of the images alone
            config = replace(config, silhouette_channel=False)
        if "train_turns_deg" not in json.loads(meta["config"]):  # fitted before the turned training crops
            config = replace(config, train_turns_deg=())
        rig = CameraRig.from_state_dict(_section(tensors, "rig"))
        background = (BackgroundModel.from_state_dict(_section(tensors, "background"))
                      if json.loads(meta.get("has_background", "false")) else None)
        appearance = tuple(EigenModel.from_state_dict(_section(tensors, f"appearance.{n}")) for n in config.limbs)
        bg_models = tuple(EigenModel.from_state_dict(_section(tensors, f"background_model.{n}"))
                          for n in config.limbs)
        poses = tuple(PoseTable.from_state_dict(_section(tensors, f"pose.{n}")) for n in config.limbs)
        search = (PersonSearch(tensors["search.regions"], tensors["search.volume"], int(meta["search_up_axis"]),
                               tensors.get("search.inner")) if "search_up_axis" in meta else None)
        views = None, None
        if any(k.startswith("view_appearance.") for k in tensors):
            views = tuple(tuple(EigenModel.from_state_dict(_section(tensors, f"{kind}.{n}")) for n in config.limbs)
                          for kind in ("view_appearance", "view_background"))
        view_poses = (tuple(PoseTable.from_state_dict(_section(tensors, f"view_pose.{n}")) for n in config.limbs)
                      if any(k.startswith("view_pose.") for k in tensors) else None)
        models = LimbModels(tensors["limbs.boxes"], tensors["limbs.extents"], appearance, bg_models, poses, search,
                            *views, tensors.get("limbs.length"), view_poses)
    except (KeyError, ValueError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: incomplete or inconsistent detector file ({err})") from err
    if device is not None:
        rig, models = rig.to(device), models.to(device)
        background = background.to(device) if background is not None else None
    return config, rig, background, models
