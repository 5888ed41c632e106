"""File formats: calibrations, frame sources (videos, image folders), joints files."""

from limbtorch.io.calibration import (
    read_calibration,
    read_easymocap,
    read_filestorage,
    read_limbtorch_json,
    read_middlebury_par,
    read_opencv_cameras,
    write_calibration,
)

__all__ = [
    "read_calibration",
    "read_easymocap",
    "read_filestorage",
    "read_limbtorch_json",
    "read_middlebury_par",
    "read_opencv_cameras",
    "write_calibration",
]
