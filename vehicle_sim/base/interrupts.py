"""Ctrl-C and SIGTERM held back over a block of work that must not be cut in two."""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM held back while the block runs, then delivered: a Ctrl-C or
    SIGTERM lands before or after the block, never inside it (where it would leave an
    output with part of a chunk, the rest of which is then lost or handed over again).
    Outside the main thread (where no signal handler can be set) the block just runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = {
        sig: signal.signal(sig, lambda s, _frame: caught.append(s))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_DFL if handler is None else handler)
        if caught:
            signal.raise_signal(caught[0])
