"""SIGINT and SIGTERM for the commands (``reproduce``, ``study``): raised as KeyboardInterrupt
and remembered, so that one Python drops (raised inside a gc callback) still stops the run at its
next progress report."""

from __future__ import annotations

import gc
import signal
import threading


def _in_gc_callback(frame) -> bool:
    """Whether ``frame`` runs inside one of `gc.callbacks` (JAX's among them): an exception
    raised there is dropped with an "Exception ignored" traceback on stderr, so the handler
    only records the signal and `Interrupts.check` raises it at the next progress report."""
    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        if frame.f_code in codes:
            return True
        frame = frame.f_back
    return False


class Interrupts:
    """SIGINT and SIGTERM as KeyboardInterrupt, and remembered. Python drops an exception
    raised while a gc or weakref callback runs (JAX registers some), so a Ctrl-C landing there
    would be lost and the run would go on to replace the old one; `check` raises it again at
    the next progress report and before the files are committed. Once ``closing`` (cleaning up
    after an interrupt, or the run committed) further signals are only recorded."""

    def __init__(self):
        self.received, self.closing, self.previous = [], False, {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():  # signal.signal needs it
            for s in (signal.SIGINT, signal.SIGTERM):
                self.previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, handler in self.previous.items():
            signal.signal(s, handler)
        return False

    def _handle(self, signum, frame):
        self.received.append(signum)
        if not self.closing and not _in_gc_callback(frame):
            raise KeyboardInterrupt

    def check(self):
        if self.received and not self.closing:
            raise KeyboardInterrupt

    def checking(self, progress):
        """``progress`` that first raises a signal Python dropped: the commands' progress
        reports are where a lost Ctrl-C is honoured."""
        def checked(done, total, note=""):
            self.check()
            progress(done, total, note)
        return checked
