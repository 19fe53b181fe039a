"""The console side of the progress protocol (`mrel_jax._types.Progress`).

The library reports ``progress(done, total, note)``; `ConsoleProgress` draws it on a stream
(stderr). On a terminal the line is redrawn in place, at most ten times a second; in a log file
(or a test) a line is printed when the stage changes and at every tenth of a loop, so the log
stays readable.
"""

from __future__ import annotations

import re
import sys
import time

_EOL = "\x1b[K"  # on a terminal: clear the rest of a redrawn line
_LOOP = re.compile(r"^(?P<stage>[^:]+): (?P<done>\d+)/(?P<total>\d+)")


class ConsoleProgress:
    """``progress(done, total, note)`` drawn as ``[done/total] note  12.3 s``."""

    def __init__(self, stream=None, enabled: bool = True):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.t0 = time.perf_counter()
        self._last_draw = 0.0
        self._last_key = None

    def write(self, text: str) -> None:
        if self.enabled:
            self.stream.write(text)
            self.stream.flush()

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        line = f"[{min(done + 1, total)}/{total}] {note}  {now - self.t0:.1f} s"
        loop = _LOOP.match(note)
        if self.tty:
            if loop and now - self._last_draw < 0.1:
                return
            self._last_draw = now
            self.write("\r" + line + _EOL)
            return
        # A log: one line per stage, and one per tenth of a loop inside it.
        key = (note, None) if loop is None else (
            loop["stage"], 10 * int(loop["done"]) // max(int(loop["total"]), 1))
        if key != self._last_key:
            self._last_key = key
            self.write(line + "\n")

    def close(self, message: str = "") -> None:
        """End the redrawn line (on a terminal) and print ``message``."""
        if self.tty:
            self.write("\r" + _EOL)
        if message:
            self.write(message + "\n")
