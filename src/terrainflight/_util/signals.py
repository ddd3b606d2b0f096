"""Stop signals of the long-running commands (``sitl``, ``offboard``): one way to end a run."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any


def _raise_interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupts_end_the_run() -> Iterator[None]:
    """Inside the block SIGTERM and SIGINT both raise :class:`KeyboardInterrupt`, as Ctrl-C does.

    SIGINT is taken also where the process inherited it ignored (a script's background job),
    so that the run still ends with its log written. Outside the main thread (where Python
    cannot set handlers) nothing changes. The previous handlers come back when the block ends.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old_term)
        signal.signal(signal.SIGINT, old_int)
