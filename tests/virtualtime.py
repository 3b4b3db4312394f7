"""An asyncio event loop in virtual time, for the fast lane.

``loop.time()`` is a virtual clock that starts at 0. When no callback is ready and no
socket or pipe has data, the loop does not sleep: it jumps its clock to the next timer.
Everything that waits on the loop's clock (``asyncio.sleep``, ``wait_for`` timeouts, the
ground station's mission clock, the in-process simulator's ticks) then runs as fast as the
CPU allows, in the same order as it would in real time, and deterministically.

Real file descriptors still work (the self-pipe that threads and signals use): they are
polled without waiting before every jump, and when there is no timer at all the loop
blocks on them as usual.

Textual reads the wall clock itself (its timers, its pilot's idle wait): inside
:func:`textual_on` it reads the loop's virtual clock instead, so a Textual app (``run_test``
and its pilot) runs on this loop in virtual time too.
"""

from __future__ import annotations

import asyncio
import contextlib
import selectors
from collections.abc import Coroutine, Iterator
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


def _no_cpu_time() -> float:
    return 0.0


@contextlib.contextmanager
def textual_on(loop: asyncio.AbstractEventLoop) -> Iterator[None]:
    """Textual on ``loop``'s clock for the block (the loop's own ``time()``).

    Textual 8 measures time with ``time.monotonic`` (``textual._time``), not with the loop,
    and on a virtual-time loop the wall clock barely moves. Its timers (``set_interval``,
    the screen's refresh, the animator) aim at ``start + k * interval`` on that clock and
    sleep the difference on the loop, so each sleep in virtual time would be longer than
    the one before. ``Pilot.press`` and ``Pilot.pause()`` wait for the app to be idle
    (``textual._wait.wait_for_idle``): idle when the process used under 1 ms of CPU
    (``process_time``) over a 20 ms sleep, else again for up to 1 s of wall time -- on a
    virtual loop that is an unknown stretch of virtual time, different every run. Here
    both read the loop's clock, and the idle wait sees no CPU used: the loop only moves its
    clock when nothing is ready to run, so after a sleep on it the app has already been
    idle. A key press then takes 2 x 20 ms of virtual time, every run the same.
    """
    import textual._parser
    import textual._time
    import textual._wait
    import textual.message_pump

    patches = [
        (textual._time, "get_time", loop.time),  # timers, animator, message timestamps
        (textual.message_pump, "time", loop.time),  # idle events
        (textual._parser, "get_time", loop.time),  # escape-sequence timeouts
        (textual._wait, "monotonic", loop.time),  # wait_for_idle's elapsed time
        (textual._wait, "process_time", _no_cpu_time),  # ... and its CPU time
    ]
    saved = [(mod, name, getattr(mod, name)) for mod, name, _ in patches]
    try:
        for mod, name, value in patches:
            setattr(mod, name, value)
        yield
    finally:
        for mod, name, value in saved:
            setattr(mod, name, value)
