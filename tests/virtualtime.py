"""An asyncio event loop in virtual time, for the fast lane.

``loop.time()`` is a virtual clock that starts at 0. When no callback is ready and no
socket or pipe has data, the loop does not sleep: it jumps its clock to the next timer.
Everything that waits on the loop's clock (``asyncio.sleep``, ``wait_for`` timeouts, the
ground station's mission clock, the in-process simulator's ticks) then runs as fast as the
CPU allows, in the same order as it would in real time, and deterministically.

Real file descriptors still work (the self-pipe that threads and signals use): they are
polled without waiting before every jump, and when there is no timer at all the loop
blocks on them as usual.
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


class _JumpingSelector:
    """A selector that, instead of waiting ``timeout`` seconds, moves the loop's clock."""

    def __init__(self, loop: VirtualTimeLoop, real: selectors.BaseSelector) -> None:
        self._loop = loop
        self._real = real

    def select(self, timeout: float | None = None):
        ready = self._real.select(0)
        if ready or timeout == 0:
            return ready
        if timeout is None:  # no timer: only real I/O (a thread, a signal) can wake us
            return self._real.select(None)
        self._loop.advance(timeout)
        return []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """A selector event loop whose ``time()`` is virtual and jumps over idle waits."""

    def __init__(self) -> None:
        self._virtual_s = 0.0
        super().__init__(_JumpingSelector(self, selectors.DefaultSelector()))  # type: ignore[arg-type]

    def time(self) -> float:
        return self._virtual_s

    def advance(self, seconds: float) -> None:
        """Move the virtual clock forward (never back)."""
        if seconds > 0:
            self._virtual_s += seconds


def run_virtual(coro: Coroutine[Any, Any, T], timeout: float | None = None) -> T:
    """Run ``coro`` to completion on a new virtual-time loop (``timeout``: virtual s)."""
    loop = VirtualTimeLoop()
    try:
        asyncio.set_event_loop(loop)
        main = coro if timeout is None else asyncio.wait_for(coro, timeout)
        return loop.run_until_complete(main)
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()
