"""A serial port that survives unplugging: open, read in a thread, reopen after errors.

Shared by ``io_bridge`` (Arduino) and ``gps`` (MIDG II). ``url`` is a device path
(``/dev/hpr-arduino``) or any pyserial URL (``socket://host:port``, ``loop://``, ``rfc2217://…``)
opened with ``serial.serial_for_url``. Callbacks run in the reader thread; services hand the
data over to their loop with ``ctx.call_soon``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import serial

log = logging.getLogger("hpr.serial")


class SerialPort:
    """Reader thread: open → (wait ``reset_wait_s``, flush input) → ``on_open`` → read → … → reopen.

    ``on_data(bytes)`` receives every chunk read; ``on_open()`` runs once the port is open, waited
    and flushed; ``on_close(reason)`` when it is lost. Failures to open are retried every
    ``reopen_period_s`` (logged once per outage).
    """

    def __init__(self, url: str, baudrate: int, *, on_data: Callable[[bytes], object],
                 on_open: Callable[[], object] | None = None, on_close: Callable[[str], object] | None = None,
                 reset_wait_s: float = 0.0, reopen_period_s: float = 1.0, read_timeout_s: float = 0.05,
                 name: str = "serial") -> None:
        self.url = url
        self.baudrate = baudrate
        self.on_data = on_data
        self.on_open = on_open
        self.on_close = on_close
        self.reset_wait_s = reset_wait_s
        self.reopen_period_s = reopen_period_s
        self.read_timeout_s = read_timeout_s
        self.name = name
        self.opens = 0
        self.open_failures = 0
        self.losses = 0
        self.bytes_read = 0
        self.bytes_written = 0
        self.write_errors = 0
        self.last_error = ""
        self._port: serial.SerialBase | None = None
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0 + self.read_timeout_s)
            self._thread = None
        self._drop(None)

    def write(self, data: bytes) -> bool:
        """Write from any thread; False if the port is not open or the write failed (the reader reopens)."""
        with self._wlock:
            port = self._port
            if port is None:
                return False
            try:
                port.write(data)
            except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                self.write_errors += 1
                self.last_error = f"write: {exc}"
                return False
        self.bytes_written += len(data)
        return True

    def _open(self) -> serial.SerialBase:
        port = serial.serial_for_url(self.url, do_not_open=True, baudrate=self.baudrate, bytesize=8,
                                     parity="N", stopbits=1, timeout=self.read_timeout_s, write_timeout=0.5)
        if "://" not in self.url:
            port.exclusive = True   # flock: a second driver on the same device fails loudly instead of sharing bytes
        port.open()
        return port

    def _drop(self, reason: str | None) -> None:
        with self._wlock:
            port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception:  # already gone with the device
                pass
            if reason is not None:
                self.losses += 1
                if self.on_close is not None:
                    self.on_close(reason)

    def _run(self) -> None:
        failing = False
        while not self._stop.is_set():
            try:
                port = self._open()
            except (serial.SerialException, OSError, ValueError) as exc:
                self.open_failures += 1
                self.last_error = f"open {self.url}: {exc}"
                if not failing:
                    log.warning("%s: cannot open %s (%s); retrying every %.1f s", self.name, self.url, exc,
                                self.reopen_period_s)
                    failing = True
                self._stop.wait(self.reopen_period_s)
                continue
            failing = False
            if self.reset_wait_s > 0:   # opening the port pulses DTR: the Mega reboots into its bootloader
                self._stop.wait(self.reset_wait_s)
            try:
                port.reset_input_buffer()   # drop boot chatter and whatever queued while nobody read
            except (serial.SerialException, OSError, AttributeError):
                pass
            with self._wlock:
                self._port = port
            self.opens += 1
            if self.on_open is not None:
                self.on_open()
            reason = "stopped"
            while not self._stop.is_set():
                try:
                    data = port.read(1)                   # blocks until a byte arrives (or the read timeout)
                    if data:
                        waiting = port.in_waiting         # ...then take whatever else is already there
                        if waiting:
                            data += port.read(min(waiting, 65536))
                except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
                    reason = str(exc) or type(exc).__name__
                    break
                if data:
                    self.bytes_read += len(data)
                    self.on_data(data)
            if self._stop.is_set():
                self._drop(None)
                return
            self.last_error = f"lost {self.url}: {reason}"
            log.warning("%s: %s; reopening", self.name, self.last_error)
            self._drop(reason)
            self._stop.wait(min(self.reopen_period_s, 0.2))
