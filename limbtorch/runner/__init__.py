"""Batch runs over captures (``propose_captures``; ``limbtorch propose MODEL CAPTURE [CAPTURE ...] -o DIR``) and the
optional Ray backend that shards their frames over workers (``pip install "limbtorch[ray]"``; ``ray=``,
``--ray [ADDRESS]``). One capture's resumable, atomic run is ``propose_to_file``."""

from limbtorch.runner.batch import output_paths, propose_captures
from limbtorch.runner.results import CaptureResult, RunSummary
from limbtorch.runner.single import CHUNK_FRAMES, content_key, detector_for, parse_frames, propose_to_file

__all__ = ["CHUNK_FRAMES", "CaptureResult", "RunSummary", "content_key", "detector_for", "output_paths",
           "parse_frames", "propose_captures", "propose_to_file"]
