"""The console side of the progress protocol (`mrel_jax._types.Progress`).

The library reports ``progress(done, total, note)``: at each stage's start (its name, and the
estimated time left once a stage has finished) and at each step of the loops inside a stage.
`ConsoleProgress` draws it on a stream (stderr) as one line per stage: on a terminal the
stage's line is redrawn in place with its loop's steps, at most ten times a second, and kept
when the next stage starts; in a log file (or a test) only the stage's first report is printed,
so the log holds one line per stage.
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
        self._stage = None  # the stage index of the line being drawn

    def write(self, text: str) -> None:
        if self.enabled:
            self.stream.write(text)
            self.stream.flush()

    def __call__(self, done: int, total: int, note: str = "") -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        head = "" if done >= total else f"[{done + 1}/{total}] "  # done = total: the end
        line = f"{head}{note}  {now - self.t0:.1f} s"
        new_stage = done != self._stage
        if self.tty:
            if not new_stage and now - self._last_draw < 0.1:
                return
            self._last_draw = now
            # A new stage keeps the previous stage's line: one line per stage on the screen.
            self.write(("\n" if new_stage and self._stage is not None else "\r") + line + _EOL)
            self._stage = done
            return
        if new_stage:  # a log: the stage's first report only
            self._stage = done
            self.write(line + "\n")

    def close(self, message: str = "") -> None:
        """End the redrawn line (on a terminal) and print ``message``."""
        if self.tty and self._stage is not None:
            self.write("\n")
            self._stage = None
        if message:
            self.write(message + "\n")


class LoopProgress(ConsoleProgress):
    """``progress(done, total, note)`` of one long loop (a study's points) drawn as
    ``[done/total] note  12.3 s``: redrawn in place on a terminal; in a log, one line per stage
    and one per tenth of a loop (``stage: done/total`` notes) inside it."""

    def __init__(self, stream=None, enabled: bool = True):
        super().__init__(stream, enabled)
        self._last_key = None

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
