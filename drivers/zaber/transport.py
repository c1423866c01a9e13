"""An async line transport over a serial port that never blocks the event loop.

The port is opened with pyserial (real ports, USB adapters and pseudo-terminals alike, so its
termios setup -- raw mode, baud rate, 8N1 -- is what a real port gets), then read and written
non-blocking on its file descriptor with ``loop.add_reader``/``add_writer``. Bytes that are
already waiting are seen by the loop's poll, so this also works on a loop with its own clock.

``after_write(fd)``, if set by whoever wires the transport to an in-loop peer (the simulator
does, ``drivers.sim.zaber_controller.announce_writes``), is called after each write, so such a
loop can wait for bytes still in flight in the kernel before letting its clock jump.

Every read has a timeout (:class:`drivers.errors.DeviceTimeout`); a port that vanishes (EOF,
EIO, the device node gone) makes every pending and later call raise
:class:`drivers.errors.DeviceDisconnected` until :meth:`SerialLineTransport.reconnect`.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import os
from typing import Any, Callable

from drivers.errors import DeviceDisconnected, DeviceTimeout
from drivers.aio import wait_for

MAX_LINE = 4096  # a longer run without a newline is garbage; it is cut and handed up as a line


class SerialLineTransport:
    """Newline-framed byte lines over a serial port.

    ``name`` is the device name used in errors. Lines are returned without their ``\\r\\n``.
    """

    def __init__(self, name: str, port: str, baudrate: int = 115200) -> None:
        self.name = name
        self.port = port
        self.baudrate = baudrate
        self._serial: Any = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._buf = bytearray()
        self._lines: collections.deque[bytes] = collections.deque()
        self._waiter: asyncio.Future[None] | None = None
        self._out = bytearray()
        self._drained: asyncio.Future[None] | None = None
        self._lost: str | None = "not connected"
        self.bytes_in = 0
        self.bytes_out = 0
        self.after_write: Callable[[int], None] | None = None

    # ------------------------------------------------------------------ lifecycle
    @property
    def is_open(self) -> bool:
        return self._fd is not None and self._lost is None

    async def open(self, timeout: float = 5.0) -> None:
        """Open the port (in a worker thread: opening a USB adapter can take a while)."""
        if self._fd is not None:
            return
        import serial  # pyserial

        loop = asyncio.get_running_loop()

        def _open():
            return (
                serial.serial_for_url(
                    self.port, baudrate=self.baudrate, timeout=0, write_timeout=0, exclusive=True
                )
                if "://" in self.port
                else serial.Serial(
                    self.port, baudrate=self.baudrate, timeout=0, write_timeout=0, exclusive=True
                )
            )

        try:
            ser = await wait_for(loop.run_in_executor(None, _open), timeout)
        except asyncio.TimeoutError:
            raise DeviceTimeout(
                self.name, f"opening {self.port} took longer than {timeout:.1f} s"
            ) from None
        except (OSError, serial.SerialException) as e:
            raise DeviceDisconnected(self.name, f"cannot open {self.port}: {e}") from None
        try:
            fd = ser.fileno()
        except Exception:  # noqa: BLE001 - URL handlers without a file descriptor
            ser.close()
            raise DeviceDisconnected(
                self.name,
                f"{self.port} has no file descriptor; only device paths "
                f"and fd-backed pyserial URLs are supported",
            ) from None
        os.set_blocking(fd, False)
        self._serial, self._fd, self._loop = ser, fd, loop
        self._buf.clear()
        self._lines.clear()
        self._out.clear()
        self._lost = None
        loop.add_reader(fd, self._on_readable)

    async def close(self) -> None:
        self._teardown("closed")

    async def reconnect(self, timeout: float = 5.0) -> None:
        """Close (if open) and open the port again, e.g. after the adapter was re-plugged."""
        self._teardown("reconnecting")
        await self.open(timeout)

    def _teardown(self, reason: str) -> None:
        if self._fd is not None and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception:  # noqa: BLE001 - closing a vanished port
                pass
        self._serial = self._fd = None
        self._fail(reason)

    def _fail(self, reason: str) -> None:
        if self._lost is None:
            self._lost = reason
        exc = DeviceDisconnected(self.name, f"{self.port}: {self._lost}")
        for fut in (self._waiter, self._drained):
            if fut is not None and not fut.done():
                fut.set_exception(exc)
        self._waiter = self._drained = None

    def _vanished(self, why: str) -> None:
        """The port went away under us: stop watching it, fail everyone waiting."""
        if self._fd is not None and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        self._lost = why
        self._fail(why)

    # ------------------------------------------------------------------ reading
    def _on_readable(self) -> None:
        assert self._fd is not None
        try:
            chunk = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            self._vanished(f"read failed: {os.strerror(e.errno or errno.EIO)}")
            return
        if not chunk:
            self._vanished("port closed by the other end (EOF)")
            return
        self.bytes_in += len(chunk)
        self._buf += chunk
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                break
            line = bytes(self._buf[:i]).rstrip(b"\r")
            del self._buf[: i + 1]
            self._lines.append(line)
        if len(self._buf) > MAX_LINE:
            self._lines.append(bytes(self._buf))
            self._buf.clear()
        if self._lines and self._waiter is not None and not self._waiter.done():
            self._waiter.set_result(None)

    async def read_line(self, timeout: float) -> bytes:
        """The next line; :class:`DeviceTimeout` if none completes within ``timeout`` seconds."""
        if self._lines:
            return self._lines.popleft()
        if self._lost is not None:
            raise DeviceDisconnected(self.name, f"{self.port}: {self._lost}")
        assert self._loop is not None
        self._waiter = self._loop.create_future()
        try:
            await wait_for(self._waiter, timeout)
        except asyncio.TimeoutError:
            partial = bytes(self._buf)
            raise DeviceTimeout(
                self.name,
                f"no reply within {timeout:.3f} s"
                + (f" (partial line {partial!r})" if partial else ""),
            ) from None
        finally:
            self._waiter = None
        return self._lines.popleft()

    def discard_input(self) -> int:
        """Drop buffered lines and any partial line (resynchronise after garbage); returns
        the number of bytes dropped."""
        n = len(self._buf) + sum(len(x) for x in self._lines)
        self._buf.clear()
        self._lines.clear()
        return n

    # ------------------------------------------------------------------ writing
    async def write(self, data: bytes, timeout: float) -> None:
        """Write all of ``data``; a full kernel buffer is waited on with ``add_writer``."""
        if self._lost is not None or self._fd is None:
            raise DeviceDisconnected(self.name, f"{self.port}: {self._lost}")
        self._out += data
        self._flush()
        if self._out and self._lost is None:
            assert self._loop is not None
            self._drained = self._loop.create_future()
            self._loop.add_writer(self._fd, self._on_writable)
            try:
                await wait_for(self._drained, timeout)
            except asyncio.TimeoutError:
                raise DeviceTimeout(
                    self.name, f"write of {len(data)} bytes did not drain in {timeout:.3f} s"
                ) from None
            finally:
                self._drained = None
        if self._lost is not None:
            raise DeviceDisconnected(self.name, f"{self.port}: {self._lost}")

    def _flush(self) -> None:
        assert self._fd is not None
        while self._out:
            try:
                n = os.write(self._fd, self._out)
            except BlockingIOError:
                return
            except OSError as e:
                self._out.clear()
                self._vanished(f"write failed: {os.strerror(e.errno or errno.EIO)}")
                return
            self.bytes_out += n
            del self._out[:n]
            if self.after_write is not None:
                self.after_write(self._fd)

    def _on_writable(self) -> None:
        self._flush()
        if not self._out and self._fd is not None and self._loop is not None:
            self._loop.remove_writer(self._fd)
            if self._drained is not None and not self._drained.done():
                self._drained.set_result(None)
