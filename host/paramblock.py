"""Parameter block format v1: the bytes the station uploads to a sensor (firmware/PROTOCOL.md, Section 1).

Pure (no I/O). ``encode`` builds the exact bytes the firmware stores; ``decode`` parses them back;
``check`` applies the firmware's commit rules (serial, image size, ranges, strings, model shape), so
the station refuses to build a block that the unit would refuse. The firmware's C code and this module
are checked against one golden-vector file (``firmware/tests/golden/vectors_v1.txt``).

Layout (little-endian, packed), M = 64 + 8 N, total 148 + 8 N bytes::

    0 magic "IRHP" | 4 u16 format_version=1 | 6 u16 block_length | 8 char[16] unit_serial
    24 u8 model_type=1 | 25 u8 poly_order N | 26 u16 width | 28 u16 height | 30 u16 reserved=0
    32 f64 u0 | 40 f64 v0 | 48 f64 k | 56 f64 s | 64 f64[N] a0, a2..aN
    M i64 calib_time_unix_s | M+8 char[16] station_id | M+24 char[32] run_id | M+56 f64 mre_px
    M+64 char[16] station_sw_version | M+80 u32 crc32 (zlib.crc32 of bytes [0, M+80))
"""
from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass, field

from host.calibration.models import ScaramuzzaModel
from host.errors import InputError

MAGIC = b"IRHP"
FORMAT_VERSION = 1
MODEL_SCARAMUZZA = 1
ORDER_MIN, ORDER_MAX = 1, 8
SHAPE_SAMPLES = 257

_HEAD = struct.Struct("<4sHH16sBBHHH4d")      # offsets 0..63
_META = struct.Struct("<q16s32sd16s")         # M .. M+79

# Reason codes, as the firmware reports them in DID 0xFD02 (PROTOCOL.md Section 6).
REASONS = {
    "bad_length": 0x02, "bad_magic": 0x03, "bad_version": 0x04, "bad_crc": 0x05,
    "wrong_serial": 0x06, "bad_model": 0x07, "bad_order": 0x08, "wrong_image": 0x09,
    "range": 0x0A, "bad_string": 0x0B, "shape": 0x0C,
}
REASON_NAMES = {v: k for k, v in REASONS.items()}

# Value ranges the firmware enforces at commit (PROTOCOL.md Section 1).
K_RANGE = (0.5, 2.0)
S_RANGE = (-0.5, 0.5)
A0_RANGE = (1.0, 10000.0)
MRE_RANGE = (0.0, 100.0)


class ParamBlockError(InputError):
    """A parameter block is malformed or would be refused by the unit. ``reason`` is the firmware's
    reason name (a key of :data:`REASONS`)."""

    def __init__(self, message: str, *, reason: str, field: str | None = None, value=None):
        self.reason = reason
        super().__init__(message, field=field, value=value)

    @property
    def reason_code(self) -> int:
        return REASONS[self.reason]


@dataclass(frozen=True)
class CalibrationMeta:
    """Calibration metadata stored with the coefficients."""

    calib_time_unix_s: int = 0
    station_id: str = ""
    run_id: str = ""
    mre_px: float = 0.0
    station_sw_version: str = ""


@dataclass(frozen=True)
class ParameterBlock:
    """A decoded block: the unit it is bound to, the model (with the image size) and the metadata."""

    serial: str
    model: ScaramuzzaModel
    meta: CalibrationMeta
    crc32: int
    reserved: int = 0
    model_type: int = MODEL_SCARAMUZZA
    raw: bytes = field(default=b"", repr=False)      # the block's bytes, as decoded


def block_length(order: int) -> int:
    """Total length in bytes of a block with polynomial order ``order``."""
    return 148 + 8 * order


def _field(text: str, size: int, name: str) -> bytes:
    if not text.isascii():
        raise ParamBlockError("must be ASCII", reason="bad_string", field=name, value=text)
    raw = text.encode("ascii")
    if len(raw) > size:
        raise ParamBlockError(f"longer than {size} bytes", reason="bad_string", field=name, value=text)
    return raw.ljust(size, b"\0")


def _text(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("ascii", errors="replace")


def pack(serial: str, model: ScaramuzzaModel, meta: CalibrationMeta, *, reserved: int = 0,
         model_type: int = MODEL_SCARAMUZZA) -> bytes:
    """The bytes of a block without any value check (tests use it to build refused blocks)."""
    order = model.order
    head = _HEAD.pack(MAGIC, FORMAT_VERSION, block_length(order), _field(serial, 16, "unit_serial"),
                      model_type, order, model.width, model.height, reserved,
                      model.u0, model.v0, model.k, model.s)
    coeffs = struct.pack(f"<{order}d", *model.a)
    tail = _META.pack(int(meta.calib_time_unix_s), _field(meta.station_id, 16, "station_id"),
                      _field(meta.run_id, 32, "run_id"), float(meta.mre_px),
                      _field(meta.station_sw_version, 16, "station_sw_version"))
    body = head + coeffs + tail
    return body + struct.pack("<I", zlib.crc32(body))


def encode(serial: str, model: ScaramuzzaModel, meta: CalibrationMeta) -> bytes:
    """The block the station uploads to unit ``serial``; raises :class:`ParamBlockError` if the unit
    would refuse it (range, string or shape rule)."""
    data = pack(serial, model, meta)
    check(decode(data), serial, model.width, model.height)
    return data


def decode(data: bytes) -> ParameterBlock:
    """Parse a block and check its structure (length, magic, version, order, CRC, model type)."""
    data = bytes(data)
    n = len(data)
    if n < 8 or n > block_length(ORDER_MAX):
        raise ParamBlockError(f"{n} bytes is not a block length", reason="bad_length", field="length", value=n)
    if data[:4] != MAGIC:
        raise ParamBlockError("bad magic", reason="bad_magic", field="magic", value=data[:4].hex())
    version = struct.unpack_from("<H", data, 4)[0]
    if version != FORMAT_VERSION:
        raise ParamBlockError("unsupported format", reason="bad_version", field="format_version", value=version)
    if n < 26:
        raise ParamBlockError("truncated header", reason="bad_length", field="length", value=n)
    order = data[25]
    if not ORDER_MIN <= order <= ORDER_MAX:
        raise ParamBlockError("polynomial order out of 1..8", reason="bad_order", field="poly_order", value=order)
    declared = struct.unpack_from("<H", data, 6)[0]
    if declared != n or n != block_length(order):
        raise ParamBlockError(f"length {n}, declared {declared}, order {order} needs {block_length(order)}",
                              reason="bad_length", field="block_length", value=declared)
    m = 64 + 8 * order
    crc = struct.unpack_from("<I", data, m + 80)[0]
    if crc != zlib.crc32(data[: m + 80]):
        raise ParamBlockError("CRC mismatch", reason="bad_crc", field="crc32", value=f"0x{crc:08x}")
    (_, _, _, serial, model_type, _, width, height, reserved, u0, v0, k, s) = _HEAD.unpack_from(data, 0)
    if model_type != MODEL_SCARAMUZZA:
        raise ParamBlockError("unknown model type", reason="bad_model", field="model_type", value=model_type)
    a = struct.unpack_from(f"<{order}d", data, 64)
    t, station, run, mre, sw = _META.unpack_from(data, m)
    model = ScaramuzzaModel(u0, v0, k, s, tuple(a), width, height)
    meta = CalibrationMeta(t, _text(station), _text(run), mre, _text(sw))
    return ParameterBlock(_text(serial), model, meta, crc, reserved, model_type, data)


def _raw_field(block: ParameterBlock, offset: int, size: int) -> bytes:
    return block.raw[offset:offset + size]


def _string_ok(raw: bytes, nonempty: bool) -> bool:
    text, _, rest = raw.partition(b"\0")
    if nonempty and not text:
        return False
    return all(0x20 <= c <= 0x7E for c in text) and not rest.strip(b"\0")


def check(block: ParameterBlock, serial: str, width: int, height: int) -> None:
    """The unit's commit rules after ``decode`` (serial, image size, ranges, strings, shape)."""
    mdl, meta = block.model, block.meta
    m = 64 + 8 * mdl.order
    if _raw_field(block, 8, 16) != _field(serial, 16, "unit_serial"):
        raise ParamBlockError(f"block is bound to unit {block.serial!r}, not {serial!r}",
                              reason="wrong_serial", field="unit_serial", value=block.serial)
    if (mdl.width, mdl.height) != (width, height):
        raise ParamBlockError(f"image size is not the sensor's {width}x{height}", reason="wrong_image",
                              field="image_size", value=f"{mdl.width}x{mdl.height}")
    ranges = [("reserved", block.reserved, 0, 0), ("u0_px", mdl.u0, 0.0, width - 1.0),
              ("v0_px", mdl.v0, 0.0, height - 1.0), ("k", mdl.k, *K_RANGE), ("s", mdl.s, *S_RANGE),
              ("a0", mdl.a[0], *A0_RANGE), ("mre_px", meta.mre_px, *MRE_RANGE),
              ("calib_time_unix_s", meta.calib_time_unix_s, 0, math.inf)]
    for name, val, lo, hi in ranges:
        if not (math.isfinite(val) and lo <= val <= hi):
            raise ParamBlockError(f"out of [{lo}, {hi}]", reason="range", field=name, value=val)
    for i, val in enumerate(mdl.a[1:], start=2):
        if not math.isfinite(val):
            raise ParamBlockError("not finite", reason="range", field=f"a{i}", value=val)
    for name, off, size, nonempty in [("unit_serial", 8, 16, True), ("station_id", m + 8, 16, False),
                                      ("run_id", m + 24, 32, False),
                                      ("station_sw_version", m + 64, 16, False)]:
        if not _string_ok(_raw_field(block, off, size), nonempty):
            raise ParamBlockError("not printable ASCII followed by NUL padding", reason="bad_string",
                                  field=name, value=_raw_field(block, off, size))
    if mdl.shape_failure_rho(width, height, SHAPE_SAMPLES) is not None:
        raise ParamBlockError("field angle does not increase over the whole image", reason="shape",
                              field="a", value=mdl.a)
