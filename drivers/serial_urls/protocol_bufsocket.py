"""pyserial URL handler ``bufsocket://HOST:PORT``: ``socket://`` with a receive buffer.

Same TCP byte stream as pyserial's ``socket://`` handler (a serial-to-TCP bridge, or the sensor
simulator's slcan adapter), but ``read`` is served from a buffer filled by large ``recv`` calls and
``in_waiting`` reports the buffered count. python-can's slcan interface reads one byte per call;
over ``socket://`` every byte costs two ``select`` calls and a ``recv`` (~5 us per byte, ~120 us per
classic CAN frame line); through this buffer about 1 us. Select it by channel URL, e.g.
``can.Bus(interface="slcan", channel="bufsocket://127.0.0.1:5000")`` after
:func:`drivers.serial_urls.register` (``drivers.can_bus.open_bus`` does that).
"""
from __future__ import annotations

import select


from serial import PortNotOpenError, SerialException
from serial.serialutil import Timeout
from serial.urlhandler import protocol_socket

RECV_SIZE = 65536


class Serial(protocol_socket.Serial):
    """pyserial's socket:// Serial with a receive buffer."""

    def open(self):
        self._rxbuf = bytearray()
        super().open()

    def _fill(self, timeout_s) -> None:
        try:
            ready, _, _ = select.select([self._socket], [], [], timeout_s)
            if ready:
                data = self._socket.recv(RECV_SIZE)
                if not data:
                    raise SerialException("socket disconnected")
                self._rxbuf += data
        except (OSError, ValueError) as exc:
            if isinstance(exc, SerialException):
                raise
            raise SerialException(f"read failed: {exc}") from exc

    @property
    def in_waiting(self):
        if not self.is_open:
            raise PortNotOpenError()
        if not self._rxbuf:
            self._fill(0)
        return len(self._rxbuf)

    def read(self, size=1):
        if not self.is_open:
            raise PortNotOpenError()
        buf = self._rxbuf
        if len(buf) >= size:
            out = bytes(buf[:size])
            del buf[:size]
            return out
        timeout = Timeout(self._timeout)
        while len(buf) < size:
            self._fill(timeout.time_left())
            if timeout.expired():
                break
        out = bytes(buf[:size])
        del buf[:size]
        return out

    def reset_input_buffer(self):
        if not self.is_open:
            raise PortNotOpenError()
        self._rxbuf.clear()
        super().reset_input_buffer()


def serial_class_for_url(url: str):
    """pyserial hook: the socket:// URL of the same address and this class."""
    if not url.lower().startswith("bufsocket://"):
        raise SerialException(f"expected a bufsocket://HOST:PORT URL, got {url!r}")
    return "socket://" + url.split("://", 1)[1], Serial


__all__ = ["Serial", "serial_class_for_url"]
