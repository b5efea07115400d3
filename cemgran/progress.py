"""Progress and logging for long stages: a bar per stage on a terminal, every event and
every solver line in the run's log file.

:class:`Reporter` is where a run's progress goes. On a terminal each running stage shows a
bar with its step and the time left (tqdm); elsewhere (a pipe, a batch job's output) short
progress lines are printed instead. The full ``PROGRESS`` lines of the FreeFEM programs,
with their solver counters, go to ``run.log`` only, unless ``verbosity`` is 2. Messages of
the library's modules (the ``cemgran`` logger) reach the reporter that is running.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import TextIO

LOGGER = logging.getLogger("cemgran")

# The fields of a PROGRESS line shown on the terminal; the others go to run.log only.
SUMMARY_FIELDS = ("step", "strain", "state", "probe", "f", "dir", "nt", "residual")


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
    """Prints progress to a terminal (bars) or a stream (lines) and appends it to a log file.

    Parameters
    ----------
    log : path-like, optional
        Log file (appended): every event and every progress line, in full.
    stream : text stream, optional
        Terminal stream (stdout by default); None silences the terminal.
    min_interval : float
        Seconds between two progress lines of the same stage (events always print).
    verbosity : int
        0: errors and warnings only on the terminal; 1 (default): events and a bar or a
        short line per stage; 2: also the programs' full progress lines.
    bar : bool, optional
        Bars instead of lines; default: when ``stream`` is a terminal and tqdm is there.
    """

    def __init__(self, log: str | Path | None = None, stream: TextIO | None = sys.stdout,
                 min_interval: float = 1.0, verbosity: int = 1, bar: bool | None = None):
        self.log = Path(log) if log else None
        if self.log:
            self.log.parent.mkdir(parents=True, exist_ok=True)
        self.stream = stream
        self.min_interval = min_interval
        self.verbosity = verbosity
        if bar is None:
            bar = bool(stream is not None and getattr(stream, "isatty", lambda: False)()
                       and _tqdm() is not None)
        self.bar = bar and verbosity >= 1
        self._bars: dict[str, object] = {}
        self._last: dict[str, float] = {}
        self._start: dict[str, float] = {}

    def _print(self, line: str) -> None:
        if self.stream is None:
            return
        if self._bars:
            _tqdm().write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def _append(self, line: str) -> None:
        if self.log:
            with open(self.log, "a") as f:
                f.write(line + "\n")

    def info(self, message: str, level: int = logging.INFO) -> None:
        """An event line: always in the log, on the terminal unless quiet (a warning or an
        error is printed even then)."""
        line = f"[{time.strftime('%H:%M:%S')}] {message}"
        self._append(line)
        if self.verbosity >= 1 or level >= logging.WARNING:
            self._print(line)

    def handler(self) -> logging.Handler:
        """A logging handler that hands the ``cemgran`` logger's records to :meth:`info`."""
        reporter = self

        class _ToReporter(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                reporter.info(record.getMessage(), record.levelno)

        return _ToReporter()

    def close(self) -> None:
        """Close the bars (a stage's bar closes when it reaches 100 %)."""
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()

    def __enter__(self) -> Reporter:
        self._handler = self.handler()
        LOGGER.addHandler(self._handler)
        LOGGER.setLevel(logging.INFO)
        return self

    def __exit__(self, *exc) -> None:
        LOGGER.removeHandler(self._handler)
        self.close()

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
        if fraction is not None and left is None:
            left = eta(self.elapsed(stage), fraction)
        if self.bar and fraction is not None:
            self._update_bar(stage, fields, fraction, left)
        now = time.monotonic()
        if fraction is not None and fraction < 1 and \
                now - self._last.get(stage, 0.0) < self.min_interval:
            return
        self._last[stage] = now
        parts = " ".join(f"{k}={v}" for k, v in fields.items() if k != "elapsed_s")
        short = " ".join(f"{k}={fields[k]}" for k in SUMMARY_FIELDS if k in fields)
        done = "" if fraction is None else \
            f" ({100 * fraction:.0f}%, left {format_duration(left)})"
        stamp = f"[{time.strftime('%H:%M:%S')}] {stage}: "
        self._append(stamp + parts + done)
        if self.verbosity >= 2:
            self._print(stamp + parts + done)
        elif self.verbosity == 1 and not (self.bar and fraction is not None):
            self._print(stamp + (short or parts) + done)

    def _update_bar(self, stage: str, fields: dict, fraction: float, left: float) -> None:
        bar = self._bars.get(stage)
        if bar is None:
            bar = self._bars[stage] = _tqdm().tqdm(
                total=1000, desc=stage, file=self.stream, leave=True, dynamic_ncols=True,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}")
        bar.n = int(round(1000 * min(max(fraction, 0.0), 1.0)))
        short = " ".join(f"{k}={fields[k]}" for k in SUMMARY_FIELDS if k in fields)
        bar.set_postfix_str(f"{short}, left {format_duration(left)}", refresh=False)
        bar.refresh()
        if fraction >= 1:
            bar.close()
            del self._bars[stage]

    def callback(self, stage: str, total_key: str | None = None,
                 total: float | str | None = None):
        """A function for :func:`cemgran.freefem.run`'s ``progress`` argument.

        With ``total_key`` and ``total``, the fraction done is ``fields[total_key] / total``;
        ``total`` may name another field (e.g. ``"nt"``, the number of time steps). From the
        second line on, the time left is extrapolated from the first line's time and
        fraction, not from the stage's start: a resumed stage starts part way (a loading
        resumed near its end would otherwise say "93 %, left 12 s" of a step that takes minutes).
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


def _tqdm():
    """The tqdm module, or None when it is not installed (lines are printed then)."""
    try:
        import tqdm
    except ImportError:
        return None
    return tqdm
