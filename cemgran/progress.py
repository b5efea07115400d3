"""Progress and logging for long stages: one line per event on the terminal and in a log file."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import TextIO


def format_duration(seconds: float) -> str:
    """``3725`` → ``"1h02m"``, ``65`` → ``"1m05s"``, ``4.2`` → ``"4.2s"``."""
    if seconds != seconds or seconds < 0:  # NaN or negative: unknown
        return "?"
    if seconds < 60:
        return f"{seconds:.1f}s"
    minutes, sec = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes}m{sec:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"


def eta(elapsed: float, fraction_done: float) -> float:
    """Seconds left by linear extrapolation of ``elapsed`` over ``fraction_done``."""
    if fraction_done <= 0:
        return float("nan")
    return elapsed * (1 - min(fraction_done, 1.0)) / fraction_done


class Reporter:
    """Prints progress lines to a stream and appends them to a log file.

    Parameters
    ----------
    log : path-like, optional
        Log file (appended).
    stream : text stream, optional
        Terminal stream (stdout by default); None silences the terminal.
    min_interval : float
        Seconds between two progress lines of the same stage (events always print).
    """

    def __init__(self, log: str | Path | None = None, stream: TextIO | None = sys.stdout,
                 min_interval: float = 1.0):
        self.log = Path(log) if log else None
        if self.log:
            self.log.parent.mkdir(parents=True, exist_ok=True)
        self.stream = stream
        self.min_interval = min_interval
        self._last: dict[str, float] = {}
        self._start: dict[str, float] = {}

    def info(self, message: str) -> None:
        """An event line (always printed)."""
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        if self.stream is not None:
            print(line, file=self.stream, flush=True)
        if self.log:
            with open(self.log, "a") as f:
                f.write(line + "\n")

    def start(self, stage: str) -> None:
        """Mark the start of a stage (for elapsed time and ETA)."""
        self._start[stage] = time.monotonic()

    def elapsed(self, stage: str) -> float:
        """Seconds since :meth:`start` of ``stage``."""
        return time.monotonic() - self._start.get(stage, time.monotonic())

    def progress(self, stage: str, fields: dict, fraction: float | None = None,
                 left: float | None = None) -> None:
        """A rate-limited progress line: ``stage key=value ... left=ETA``.

        ``left`` (seconds) overrides the extrapolation from the stage's start."""
        now = time.monotonic()
        if fraction is not None and fraction < 1 and \
                now - self._last.get(stage, 0.0) < self.min_interval:
            return
        self._last[stage] = now
        parts = " ".join(f"{k}={v}" for k, v in fields.items() if k != "elapsed_s")
        if fraction is not None:
            if left is None:
                left = eta(self.elapsed(stage), fraction)
            parts += f" ({100 * fraction:.0f}%, left {format_duration(left)})"
        self.info(f"{stage}: {parts}")

    def callback(self, stage: str, total_key: str | None = None,
                 total: float | str | None = None):
        """A function for :func:`cemgran.freefem.run`'s ``progress`` argument.

        With ``total_key`` and ``total``, the fraction done is ``fields[total_key] / total``;
        ``total`` may name another field (e.g. ``"nt"``, the number of time steps). From the
        second line on, the time left is extrapolated from the first line's time and
        fraction, not from the stage's start: a resumed stage starts part way (a loading
        resumed at step 100 of 109 said "93 %, left 12 s" of a step that took 2.5 min).
        """
        self.start(stage)
        origin: list[tuple[float, float]] = []

        def _cb(fields: dict) -> None:
            fraction = None
            if total_key and total:
                try:
                    denom = float(fields[total]) if isinstance(total, str) else total
                    fraction = abs(float(fields[total_key])) / denom
                except (KeyError, ValueError, ZeroDivisionError):
                    fraction = None
            left = None
            if fraction is not None:
                now = time.monotonic()
                if not origin:
                    origin.append((now, fraction))
                elif fraction > origin[0][1]:
                    t1, f1 = origin[0]
                    left = eta(now - t1, (fraction - f1) / (1 - f1)) if f1 < 1 else 0.0
            self.progress(stage, fields, fraction, left=left)

        return _cb
