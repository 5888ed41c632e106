"""What a batch run reports: each capture's result (``CaptureResult``), the run's (``RunSummary``), and the overall
progress bar with one line per capture that both backends drive."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

__all__ = ["CaptureResult", "RunSummary"]

# A capture's own fault (unreadable or missing files, other cameras, bad --frames, a failed write): reported in
# one line and skipped, the other captures finish. Anything else is a bug and stops the run.
_FAILURES = (ValueError, TypeError, IndexError, OSError, RuntimeError)


@dataclass(frozen=True)
class CaptureResult:
    """How one capture's run ended: ``output`` written with ``frames`` frames in ``seconds``, or ``error`` (then
    no output was written; finished chunks wait in ``<output>.parts/`` for a rerun)."""

    capture: Path
    output: Path
    frames: int
    seconds: float
    error: str | None = None

    def line(self) -> str:
        """One line for people: what was written, or why it failed."""
        if self.error is not None:
            error = self.error.removeprefix(f"{self.capture}: ")  # errors that name the folder already
            return f"FAILED {self.capture}: {error}"
        return f"ok     {self.capture}: {self.frames} frames -> {self.output} ({self.seconds:.1f} s)"


@dataclass(frozen=True)
class RunSummary:
    """Every capture's result, in the order given, and the run's wall time in seconds."""

    results: tuple[CaptureResult, ...]
    seconds: float

    @property
    def failures(self) -> tuple[CaptureResult, ...]:
        """The captures that failed."""
        return tuple(r for r in self.results if r.error is not None)

    @property
    def frames(self) -> int:
        """Frames written, over every capture that finished."""
        return sum(r.frames for r in self.results if r.error is None)

    def line(self) -> str:
        """The run in one line: captures, frames, seconds, failures."""
        rate = f" ({self.frames / self.seconds:.2f} frames/s)" if self.seconds > 0 and self.frames else ""
        failed = (f"; {len(self.failures)} failed: {', '.join(str(r.capture) for r in self.failures)}"
                  if self.failures else "; none failed")
        return (f"{len(self.results)} captures, {len(self.results) - len(self.failures)} written, {self.frames} "
                f"frames in {self.seconds:.1f} s{rate}{failed}")


class _Reporter:
    """The overall bar (one step per capture; frames so far and frames/s as its postfix) and one line per capture
    (failures on stderr)."""

    def __init__(self, total: int, progress: bool) -> None:
        self.bar: Any = tqdm(total=total, desc="propose", unit="capture", disable=not progress)
        self.lines, self.frames, self.start = progress, 0, time.perf_counter()

    def chunk(self, frames: int) -> None:
        self.frames += frames
        rate = self.frames / max(time.perf_counter() - self.start, 1e-9)
        self.bar.set_postfix_str(f"{self.frames} frames, {rate:.2f} frames/s")

    def done(self, result: CaptureResult) -> CaptureResult:
        self.bar.update(1)
        if self.lines:
            tqdm.write(result.line(), file=sys.stderr if result.error is not None else sys.stdout)
        return result

    def close(self) -> None:
        self.bar.close()


def _failure(err: BaseException) -> str:
    """An error as one line (its message; the type's name when it has none)."""
    return " ".join(str(err).split()) or type(err).__name__
