"""The adapter side of the slcan (Lawicel / CANable ASCII) serial protocol, for simulators.

An slcan adapter is a serial device: the host writes commands terminated by CR (``O`` open,
``C`` close, ``S0``..``S8`` nominal bitrate, ``Y2``/``Y5`` CAN FD data bitrate, ``V`` version,
``N`` serial number, ``tIIILDD..`` classic frame, ``dIIIL..``/``bIIIL..`` FD frame without/with
bitrate switch, ``T``/``D``/``B`` the 29-bit forms); the adapter answers CR (OK) or BEL (error)
and sends each received bus frame as the same kind of line. This module turns lines into
:class:`SlcanFrame` and back; :class:`SlcanAdapterState` keeps the open/bitrate state. It is the
protocol python-can's ``slcan`` interface speaks (``can.interfaces.slcan``), so a server built on it
is opened with ``can.Bus(interface="slcan", channel="socket://HOST:PORT")``.
"""
from __future__ import annotations

from dataclasses import dataclass

from drivers.can_bus import CAN_FD_DLC_SIZES, fd_dlc_size

OK = b"\r"
ERROR = b"\a"

#: Lawicel ``Sn`` codes -> nominal bitrate, bit/s
BITRATE_CODES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000,
                 "S5": 250_000, "S6": 500_000, "S7": 750_000, "S8": 1_000_000, "S9": 83_300}
DATA_BITRATE_CODES = {"Y2": 2_000_000, "Y5": 5_000_000}


class SlcanLineError(ValueError):
    """A line that is not a valid slcan frame (bad id, DLC or hex data)."""


@dataclass(frozen=True)
class SlcanFrame:
    arbitration_id: int
    data: bytes
    extended: bool = False
    fd: bool = False
    brs: bool = False

    def to_line(self) -> bytes:
        """The frame as the adapter sends it (CR-terminated)."""
        n = len(self.data)
        if self.fd:
            size = fd_dlc_size(n)
            data = self.data + b"\0" * (size - n)
            letter = ("B" if self.brs else "D") if self.extended else ("b" if self.brs else "d")
            dlc = f"{CAN_FD_DLC_SIZES.index(size):X}"
        else:
            if n > 8:
                raise SlcanLineError(f"a classic frame carries at most 8 bytes, not {n}")
            data = self.data
            letter = "T" if self.extended else "t"
            dlc = str(n)
        ident = f"{self.arbitration_id:08X}" if self.extended else f"{self.arbitration_id:03X}"
        return (letter + ident + dlc + data.hex().upper()).encode("ascii") + OK


def parse_frame(line: str) -> SlcanFrame:
    """A ``t``/``T``/``d``/``D``/``b``/``B`` line (without its CR) -> :class:`SlcanFrame`."""
    kind = line[:1]
    if kind not in ("t", "T", "d", "D", "b", "B"):
        raise SlcanLineError(f"not a frame line: {line!r}")
    extended = kind in ("T", "D", "B")
    id_len = 8 if extended else 3
    try:
        ident = int(line[1:1 + id_len], 16)
        dlc = int(line[1 + id_len], 16)
    except (ValueError, IndexError) as exc:
        raise SlcanLineError(f"bad id or DLC in {line!r}") from exc
    fd = kind in ("d", "D", "b", "B")
    if (not fd and dlc > 8) or ident > (0x1FFFFFFF if extended else 0x7FF):
        raise SlcanLineError(f"bad id or DLC in {line!r}")
    n = CAN_FD_DLC_SIZES[dlc] if fd else dlc
    hexdata = line[2 + id_len:]
    if len(hexdata) != 2 * n:
        raise SlcanLineError(f"{line!r}: DLC says {n} bytes, line carries {len(hexdata) / 2:g}")
    try:
        data = bytes.fromhex(hexdata)
    except ValueError as exc:
        raise SlcanLineError(f"bad hex data in {line!r}") from exc
    return SlcanFrame(ident, data, extended, fd, kind in ("b", "B"))


@dataclass
class SlcanAdapterState:
    """What the host configured on the adapter: open or closed, the rates it asked for."""

    is_open: bool = False
    listen_only: bool = False
    bitrate: int | None = None
    data_bitrate: int | None = None

    def command(self, line: str) -> bytes:
        """Handle one non-frame command; returns the reply bytes (CR, BEL or a reply line)."""
        if line == "":
            return OK                     # python-can writes an empty line when no FD rate is set
        if line in ("O", "L"):
            self.is_open, self.listen_only = True, line == "L"
            return OK
        if line == "C":
            self.is_open = False
            return OK
        if line in BITRATE_CODES:
            if self.is_open:
                return ERROR
            self.bitrate = BITRATE_CODES[line]
            return OK
        if line in DATA_BITRATE_CODES:
            if self.is_open:
                return ERROR
            self.data_bitrate = DATA_BITRATE_CODES[line]
            return OK
        if line == "V":
            return b"V1013" + OK
        if line == "N":
            return b"NSIM1" + OK
        if line[:1] in ("s", "F", "Z", "M", "m"):   # BTR register, status flags, timestamps, filters
            return OK
        return ERROR
