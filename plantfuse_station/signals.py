"""Stop signals before and around the event loop.

``plantfuse`` installs :func:`install_early` first thing: until a command takes over, SIGINT,
SIGTERM and SIGHUP raise :class:`SignalExit`, which the CLI turns into one line and the exit
code ``128 + N`` (nothing has touched the hardware yet, so stopping at once is safe). A
capture switches to :func:`defer` just before its event loop starts: a signal is then only
noted in :data:`PENDING`, and the capture, once its own loop handlers are in place
(:class:`plantfuse_station.capture.SignalStop`), aborts safely with it.
"""

from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # Ctrl-C, kill / systemd, a closed terminal
PENDING: list[str] = []


class SignalExit(BaseException):
    """A stop signal arrived before a command could act on it safely."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name

    @property
    def exit_code(self) -> int:
        return 128 + int(getattr(signal, self.name))


def _raise(signum: int, _frame) -> None:
    raise SignalExit(signal.Signals(signum).name)


def _note(signum: int, _frame) -> None:
    PENDING.append(signal.Signals(signum).name)


def _install(handler) -> None:
    for sig in STOP_SIGNALS:
        try:
            signal.signal(sig, handler)
        except (ValueError, OSError):  # not the main thread
            pass


def install_early() -> None:
    _install(_raise)


def defer() -> None:
    """Note stop signals in :data:`PENDING` instead of raising (see the module docstring)."""
    _install(_note)


def take_pending() -> str | None:
    """The first stop signal noted since :func:`defer`, if any (and forget them)."""
    first = PENDING[0] if PENDING else None
    PENDING.clear()
    return first
