"""Progress of a long command on one terminal line: units done / total, elapsed time, time left.

    with Progress(total=75, label="paper") as bar:
        for ...:
            ...
            bar.advance(note="D seed 2 trial 7")

It draws only when its stream (stderr by default) is a terminal; into a file, a pipe or a CI log it
writes nothing, so output meant for machines stays clean. The line is redrawn in place (carriage
return, erase to end of line) at most every `min_interval_s`, and always on the last unit.

The time left is the mean time per unit so far times the units left: with units of equal cost
(trials of one experiment) it is close from the first few; with mixed costs it is a rough guide.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

ERASE_TO_EOL = "\x1b[K"


def format_duration(seconds: float | None) -> str:
    """H:MM:SS over an hour, else M:SS; '--:--' when not known yet."""
    if seconds is None or seconds != seconds or seconds < 0 or seconds == float("inf"):
        return "--:--"
    s = int(round(seconds))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


class Progress:
    """One progress line for `total` units of work; a no-op when `stream` is not a terminal."""

    def __init__(self, total: int, label: str = "", stream: TextIO | None = None,
                 clock: Callable[[], float] = time.monotonic, min_interval_s: float = 0.2, width: int = 20):
        if int(total) != total or total < 1:
            raise ValueError(f"progress total must be a whole number >= 1, got {total!r}")
        self.total = int(total)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = is_terminal(self.stream)
        self.clock = clock
        self.min_interval_s = min_interval_s
        self.width = width
        self.done = 0
        self.note = ""
        self.t0 = clock()
        self._last_draw = None
        self._drawn = False

    # ---- figures
    def elapsed_s(self) -> float:
        return self.clock() - self.t0

    def eta_s(self) -> float | None:
        """Seconds left at the mean rate so far; None before the first unit."""
        if self.done <= 0:
            return None
        return self.elapsed_s() / self.done * (self.total - self.done)

    def line(self) -> str:
        filled = int(self.width * self.done / self.total)
        bar = "#" * filled + "." * (self.width - filled)
        parts = [self.label] if self.label else []
        parts += [f"[{bar}]", f"{self.done}/{self.total}", f"elapsed {format_duration(self.elapsed_s())}",
                  f"left {format_duration(self.eta_s())}"]
        if self.note:
            parts.append(self.note)
        return "  ".join(parts)

    # ---- updates
    def update(self, done: int, note: str | None = None):
        """Set the units done (0..total) and redraw if due."""
        if done < 0 or done > self.total:
            raise ValueError(f"progress: {done} done is outside 0..{self.total}")
        self.done = int(done)
        if note is not None:
            self.note = note
        self._draw(force=self.done == self.total)

    def advance(self, n: int = 1, note: str | None = None):
        self.update(min(self.done + n, self.total), note)

    def _draw(self, force=False):
        if not self.enabled:
            return
        now = self.clock()
        if not force and self._last_draw is not None and now - self._last_draw < self.min_interval_s:
            return
        self._last_draw = now
        try:
            self.stream.write("\r" + self.line() + ERASE_TO_EOL)
            self.stream.flush()
            self._drawn = True
        except (OSError, ValueError):  # the terminal went away: stop drawing, keep the work going
            self.enabled = False

    def clear(self):
        """Erase the progress line (before other output goes to the same terminal)."""
        if self.enabled and self._drawn:
            try:
                self.stream.write("\r" + ERASE_TO_EOL)
                self.stream.flush()
            except (OSError, ValueError):
                self.enabled = False

    def echo(self, text: str, file: TextIO | None = None):
        """Print a line of ordinary output (stdout by default) above the progress line."""
        self.clear()
        print(text, file=sys.stdout if file is None else file, flush=True)
        if self._drawn:
            self._draw(force=True)

    def close(self):
        """Draw the final state and end the line (only if anything was drawn)."""
        if self.enabled and self._drawn:
            self._draw(force=True)
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self.enabled = False

    def __enter__(self):
        self._draw(force=True)
        return self

    def __exit__(self, *exc):
        self.close()
        return False
