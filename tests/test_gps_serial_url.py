"""The serial reader on pyserial URLs (socket://) and device paths: data flows, a dropped
connection is reopened, a busy device is refused (exclusive open)."""

from __future__ import annotations

import socket
import threading

import serial

from services.gps import midg
from services.io_bridge.serial_port import SerialPort
from services.sim.emulated_devices import EmulatedMidg
from tests.conftest import wait_until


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
    reader = midg.MidgReader()
    got: list[midg.Frame] = []
    lock = threading.Lock()

    def on_data(d: bytes) -> None:
        with lock:
            got.extend(reader.feed(d))
    sp = SerialPort(f"socket://127.0.0.1:{port_no}", 115200, on_data=on_data, reopen_period_s=0.05, name="t")
    sp.start()
    try:
        assert accepted.acquire(timeout=5)
        assert wait_until(lambda: sp.opens == 1, 5)    # opened and flushed (the flush drops earlier bytes)
        conns[0].sendall(midg.encode_status(1) * 3)
        assert wait_until(lambda: len(got) == 3, 5)
        conns[0].close()                            # the far end goes away
        assert accepted.acquire(timeout=5)          # ...and the reader connects again
        assert wait_until(lambda: sp.opens == 2, 5)
        conns[1].sendall(midg.encode_status(2))
        assert wait_until(lambda: len(got) == 4, 5)
        assert sp.losses == 1 and sp.opens == 2
        assert sp.write(b"\x81\xa1\x01\x00\x01\x01")
        assert conns[1].recv(16) == b"\x81\xa1\x01\x00\x01\x01"
    finally:
        sp.close()
        for c in conns:
            c.close()
        srv.close()


def test_device_path_is_opened_exclusively():
    dev = EmulatedMidg()
    sp = SerialPort(dev.path, 115200, on_data=lambda d: None, reopen_period_s=0.05, name="t")
    sp.start()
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
        sp.close()
        dev.close()
