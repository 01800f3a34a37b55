"""pyserial URL handlers of the station (``serial.protocol_handler_packages`` entries).

``bufsocket://HOST:PORT``: the byte stream of ``socket://HOST:PORT`` with a receive buffer, see
:mod:`drivers.serial_urls.protocol_bufsocket`. :func:`register` makes pyserial find them.
"""
from __future__ import annotations

PACKAGE = __name__


def register() -> None:
    """Add this package to pyserial's URL handler search path (idempotent)."""
    import serial

    if PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(PACKAGE)
