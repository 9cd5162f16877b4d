"""A small progress bar on stderr for long command-line work (no extra dependency)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """Draws ``label [#####.....]  42/100  3.1 s`` on one line of a stream.

    Call the instance with ``(done, total)``; it redraws at most every 0.1 s, and always at the
    end. On a stream that is not a terminal it prints only the final line, so logs stay clean.
    """

    def __init__(self, label: str, *, stream: TextIO | None = None, width: int = 30) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self._t0 = time.perf_counter()
        self._last = 0.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._done = False

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        final = total > 0 and done >= total
        if not final and now - self._last < 0.1:
            return
        self._last = now
        if not self._tty and not final:
            return
        frac = 0.0 if total <= 0 else min(1.0, done / total)
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        line = f"{self.label} [{bar}] {done}/{total}  {now - self._t0:.1f} s"
        if self._tty:
            self.stream.write("\r" + line + ("\n" if final else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
        if final:
            self._done = True

    def close(self) -> None:
        """End the line if the bar never reached its total (e.g. after an error)."""
        if self._tty and not self._done and self._last:
            self.stream.write("\n")
            self.stream.flush()
