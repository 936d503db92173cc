"""Stopping a training run cleanly: SIGINT/SIGTERM set a flag that the host loop reads between
calls, so the run finishes its call, writes a checkpoint and returns "interrupted"."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


class StopFlag:
    """Set by SIGINT/SIGTERM (or by `request`): the loop finishes its call, checkpoints, stops."""

    def __init__(self) -> None:
        self.signum: int | None = None

    def request(self, signum: int = signal.SIGTERM) -> None:
        self.signum = signum

    def __bool__(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        """The signal's name ("SIGTERM"), or "stop" when none was received."""
        return signal.Signals(self.signum).name if self.signum is not None else "stop"


@contextlib.contextmanager
def graceful_signals(flag: StopFlag) -> Iterator[StopFlag]:
    """Routes SIGINT and SIGTERM to `flag` for the duration (main thread only).

    A second SIGINT while a stop is pending raises KeyboardInterrupt (the user insists).
    Previous handlers are restored on exit.
    """
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    sigs = (signal.SIGINT, signal.SIGTERM)
    old = {s: signal.getsignal(s) for s in sigs}

    def handler(signum, frame):
        if flag and signum == signal.SIGINT:
            raise KeyboardInterrupt
        flag.request(signum)

    for s in sigs:
        signal.signal(s, handler)
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


__all__ = ["StopFlag", "graceful_signals"]
