"""Stop signals before a command's own handlers are in place.

``plantfuse`` installs :func:`install_early` first thing: until a command takes over (a
capture's loop handlers, :class:`plantfuse_station.acquisition.capture.SignalStop`; the daemon's), SIGINT,
SIGTERM and SIGHUP raise :class:`SignalExit`, which the CLI turns into one line and the exit
code ``128 + N``. Nothing is connected before those handlers exist, so stopping at once is
safe, and it is immediate (a signal noted for later would wait for the station to be built).
"""

from __future__ import annotations

import signal

from plantfuse_station.exit_codes import STOP_SIGNALS


class SignalExit(BaseException):
    """A stop signal arrived before a command could act on it safely."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.name = name

    @property
    def exit_code(self) -> int:
        return 128 + int(getattr(signal, self.name))


RECEIVED: list[
    str
] = []  # every stop signal _raise saw (a C extension's import may swallow the exception)


def _raise(signum: int, _frame) -> None:
    name = signal.Signals(signum).name
    RECEIVED.append(name)
    raise SignalExit(name)


def install_early() -> None:
    for sig in STOP_SIGNALS:
        try:
            signal.signal(sig, _raise)
        except (ValueError, OSError):  # not the main thread
            pass
