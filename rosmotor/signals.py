"""
SIGTERM as a stop request for the commands that write a bag in this process.

Timeouts, systemd and batch schedulers stop a program with SIGTERM. Python's
default dies on the spot and leaves the bag unclosed. Inside
:func:`stop_on_sigterm` the signal only sets a flag; the command's loop calls
:func:`check` where a whole tick (or block of ticks) has been written, and
:class:`Terminated` unwinds from there like Ctrl-C, so every ``with`` and
``finally`` closes what it holds.
"""
import contextlib
import signal
from types import FrameType
from typing import Iterator, List, Optional

#: Exit status of a run stopped by SIGTERM (as a shell reports it).
EXIT_SIGTERM = 128 + int(signal.SIGTERM)

_requested: List[int] = []


class Terminated(KeyboardInterrupt):
    """
    SIGTERM arrived; raised by :func:`check` at the next safe point.
    """


def _note(signum: int, frame: Optional[FrameType]) -> None:
    # Only a flag: raising here could cut a message in half inside the bag writer.
    _requested.append(signum)


def requested() -> bool:
    """
    Whether SIGTERM arrived since :func:`stop_on_sigterm` was entered.
    """
    return bool(_requested)


def check() -> None:
    """
    Raise :class:`Terminated` if SIGTERM arrived.
    """
    if _requested:
        raise Terminated()


@contextlib.contextmanager
def stop_on_sigterm() -> Iterator[None]:
    """
    Within the block, SIGTERM sets the flag that :func:`check` reads.

    A second SIGTERM changes nothing, so it cannot break the closing of the bag.
    The previous handler comes back afterwards.
    """
    del _requested[:]
    old = signal.signal(signal.SIGTERM, _note)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
