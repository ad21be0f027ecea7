"""The serial reader on pyserial URLs (socket://) and device paths: data flows, a dropped
connection is reopened, a busy device is refused (exclusive open). A thread here calls
``SerialPort.read`` as the runner's reader thread does."""

from __future__ import annotations

import socket
import threading

import serial

from services.gps import midg
from services.io_bridge.serial_port import Data, Lost, Opened, SerialPort
from services.sim.emulated_devices import EmulatedMidg
from tests.conftest import wait_until


class Reader:
    """``port.read(stop)`` over and over on a thread, every event kept in order."""

    def __init__(self, port: SerialPort) -> None:
        self.port = port
        self.events: list = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            ev = self.port.read(self.stop)
            if ev is not None:
                self.events.append(ev)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        assert not self.thread.is_alive(), "read() did not return after stop"
        self.port.close()


def test_socket_url_and_reconnect():
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(2)
    port_no = srv.getsockname()[1]
    conns: list[socket.socket] = []
    accepted = threading.Semaphore(0)

    def serve():
        for _ in range(2):
            c, _ = srv.accept()
            conns.append(c)
            accepted.release()
    threading.Thread(target=serve, daemon=True).start()
    sp = SerialPort(f"socket://127.0.0.1:{port_no}", 115200, reopen_period_s=0.05, name="t")
    rd = Reader(sp)

    def frames() -> list[midg.Frame]:
        parser = midg.MidgReader()
        return [f for ev in list(rd.events) if isinstance(ev, Data) for f in parser.feed(ev.data)]
    got = frames
    try:
        assert accepted.acquire(timeout=5)
        assert wait_until(lambda: sp.opens == 1, 5)    # opened and flushed (the flush drops earlier bytes)
        conns[0].sendall(midg.encode_status(1) * 3)
        assert wait_until(lambda: len(got()) == 3, 5)
        conns[0].close()                            # the far end goes away
        assert accepted.acquire(timeout=5)          # ...and the reader connects again
        assert wait_until(lambda: sp.opens == 2, 5)
        conns[1].sendall(midg.encode_status(2))
        assert wait_until(lambda: len(got()) == 4, 5)
        assert sp.losses == 1 and sp.opens == 2
        kinds = [type(ev) for ev in rd.events if not isinstance(ev, Data)]
        assert kinds == [Opened, Lost, Opened]          # in the order the loop must see them
        assert sp.write(b"\x81\xa1\x01\x00\x01\x01")
        assert conns[1].recv(16) == b"\x81\xa1\x01\x00\x01\x01"
    finally:
        rd.close()
        for c in conns:
            c.close()
        srv.close()


def test_device_path_is_opened_exclusively():
    dev = EmulatedMidg()
    sp = SerialPort(dev.path, 115200, reopen_period_s=0.05, name="t")
    rd = Reader(sp)
    try:
        assert wait_until(lambda: sp.is_open, 5)
        other = serial.serial_for_url(dev.path, 115200, do_not_open=True)
        other.exclusive = True
        try:
            other.open()
            opened = True
        except serial.SerialException:
            opened = False
        finally:
            other.close()
        assert not opened, "a second driver could open the same device"
    finally:
        rd.close()
        dev.close()
