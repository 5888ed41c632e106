"""File formats: calibrations, frame sources (videos, image folders), joints files; ``atomic_file``, how every
writer here replaces a file (a temporary file renamed into place)."""

from limbtorch.io._atomic import atomic_file, ordinary_mode
from limbtorch.io.calibration import (
    read_calibration,
    read_camera_toml,
    read_easymocap,
    read_filestorage,
    read_limbtorch_json,
    read_middlebury_par,
    read_opencv_cameras,
    read_panoptic_json,
    read_qualisys_qca,
    write_calibration,
    write_camera_toml,
    write_easymocap,
)
from limbtorch.io.frames import ImageFolderFrames, VideoFrames, open_frames
from limbtorch.io.joints import read_joints, write_joints

__all__ = [
    "ImageFolderFrames",
    "VideoFrames",
    "atomic_file",
    "ordinary_mode",
    "open_frames",
    "read_calibration",
    "read_camera_toml",
    "read_easymocap",
    "read_filestorage",
    "read_joints",
    "read_limbtorch_json",
    "read_middlebury_par",
    "read_opencv_cameras",
    "read_panoptic_json",
    "read_qualisys_qca",
    "write_calibration",
    "write_camera_toml",
    "write_easymocap",
    "write_joints",
]
