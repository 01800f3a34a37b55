"""Generate firmware/tests/golden/vectors_v1.txt from the Python camera model and host/paramblock.py.

    .venv/bin/python firmware/tests/gen_golden.py      (from the repository root)

The C tests (test_golden, test_golden_float, ...) and pytest (tests/firmware) read the output.
Line format (space separated, numbers as Python repr, so strtod reads them exactly):
    case <name> <serial> <u0> <v0> <k> <s> <width> <height> <N> <a0> <a2> ... <aN>
    meta <calib_time_unix_s> <station_id> <run_id> <mre_px> <station_sw_version>
    block <hex of the encoded block>
    c2w <u> <v> <x> <y> <z> <px_per_rad>     (px_per_rad: pixel shift per radian of ray error)
    w2c <x> <y> <z> <u> <v> <theta_deg>      (nan nan: no image)
    bad <reason_code> <what> <hex>           (a block the unit must refuse, with its reason code)
    end
"""
from __future__ import annotations

import struct
import sys
import zlib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from host import paramblock as pb  # noqa: E402
from host.calibration.models import TABLE2_TRUE_INTRINSICS, ScaramuzzaModel  # noqa: E402

OUT = ROOT / "firmware" / "tests" / "golden" / "vectors_v1.txt"
F_PX = 2.3 * 1000.0 / 17.0


def fit_equidistant(order: int, u0, v0, k, s) -> ScaramuzzaModel:
    """A model whose rays follow rho = f theta up to 105 deg, fitted with (a0, a2..aN)."""
    theta = np.radians(np.linspace(0.5, 105.0, 400))
    rho = F_PX * theta
    p = rho / np.tan(theta)                        # P(rho) such that atan2(rho, P) = theta
    powers = [0] + list(range(2, order + 1))
    scale = 200.0                                  # fit in rho / 200 for conditioning
    A = np.stack([(rho / scale) ** e for e in powers], -1)
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    return ScaramuzzaModel(u0, v0, k, s, tuple(float(c / scale ** e) for c, e in zip(coef, powers)))


def px_per_rad(m: ScaramuzzaModel, ray: np.ndarray) -> float:
    """Largest pixel shift per radian of rotation of ``ray`` (spectral norm of the 2x2 Jacobian)."""
    ray = ray / np.linalg.norm(ray)
    e1 = np.cross(ray, [0.0, 0.0, 1.0] if abs(ray[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(ray, e1)
    h = 1e-6
    J = np.stack([(m.project((ray + h * e)[None])[0][0] - m.project((ray - h * e)[None])[0][0]) / (2 * h)
                  for e in (e1, e2)], -1)
    return float(np.linalg.norm(J, 2))


def r(x: float) -> str:
    return repr(float(x))


def case_lines(name, serial, m: ScaramuzzaModel, meta: pb.CalibrationMeta, rng) -> list[str]:
    out = [f"case {name} {serial} {r(m.u0)} {r(m.v0)} {r(m.k)} {r(m.s)} {m.width} {m.height} {m.order} "
           + " ".join(r(a) for a in m.a)]
    out.append(f"meta {meta.calib_time_unix_s} {meta.station_id} {meta.run_id} {r(meta.mre_px)} "
               f"{meta.station_sw_version}")
    block = pb.encode(serial, m, meta)
    out.append("block " + block.hex())
    # cam2world: a grid over the image, the corners, the principal point
    us = np.concatenate([np.linspace(0, m.width - 1, 13), [m.u0, 0, m.width - 1]])
    vs = np.concatenate([np.linspace(0, m.height - 1, 10), [m.v0, 0, m.height - 1]])
    pts = [(u, v) for u in us for v in vs]
    pts += [tuple(p) for p in rng.uniform([0, 0], [m.width - 1, m.height - 1], (40, 2))]
    for u, v in pts:
        ray = m.unproject([[u, v]])[0]
        out.append(f"c2w {r(u)} {r(v)} {r(ray[0])} {r(ray[1])} {r(ray[2])} {r(px_per_rad(m, ray))}")
    # world2cam: field angles 0..95 deg, all azimuths, vectors of any length
    # (the Python model returns NaN for a ray exactly on the optical axis, so theta = 0 is left out;
    # the C tests check that case, (u0, v0), on their own)
    thetas = np.concatenate([[1e-9, 95.0], np.linspace(0.0, 95.0, 39)[1:], rng.uniform(0, 95, 60)])
    for th in thetas:
        for phi in rng.uniform(-np.pi, np.pi, 3):
            t = np.radians(th)
            scale = float(rng.uniform(0.2, 5.0))
            X = scale * np.array([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)])
            uv = m.project(X[None])[0][0]
            out.append(f"w2c {r(X[0])} {r(X[1])} {r(X[2])} {r(uv[0])} {r(uv[1])} {r(th)}")
    for X in ([0.0, 0.0, 0.0], [1e-6, 0.0, -1.0]):   # no image: zero vector, 179.99994 deg
        uv = m.project(np.array([X]))[0][0]
        assert np.isnan(uv).all(), (name, X, uv)
        out.append(f"w2c {r(X[0])} {r(X[1])} {r(X[2])} nan nan 180.0")
    return out


def reseal(data: bytes) -> bytes:
    """Recompute the CRC of an edited block (so only the intended rule is broken)."""
    n = data[25]
    m = 64 + 8 * n
    return data[: m + 80] + struct.pack("<I", zlib.crc32(data[: m + 80]))


def bad_lines(serial: str, m: ScaramuzzaModel, meta: pb.CalibrationMeta) -> list[str]:
    good = pb.encode(serial, m, meta)
    mm = 64 + 8 * m.order

    def patch(data: bytes, off: int, raw: bytes) -> bytes:
        return data[:off] + raw + data[off + len(raw):]

    cases = [
        ("crc", 0x05, patch(good, 40, struct.pack("<d", m.v0 + 1e-9))),
        ("crc_field", 0x05, patch(good, len(good) - 4, b"\0\0\0\0")),
        ("magic", 0x03, reseal(patch(good, 0, b"IRHQ"))),
        ("version", 0x04, reseal(patch(good, 4, struct.pack("<H", 2)))),
        ("truncated", 0x02, good[:-1]),
        ("extended", 0x02, good + b"\0"),
        ("declared_length", 0x02, reseal(patch(good, 6, struct.pack("<H", len(good) + 8)))),
        ("order_9", 0x08, reseal(patch(good, 25, bytes([9])))),
        ("order_0", 0x08, patch(good, 25, bytes([0]))),
        ("model_type", 0x07, reseal(patch(good, 24, bytes([2])))),
        ("serial", 0x06, pb.pack("IRHS-9999", m, meta)),
        ("image_size", 0x09, pb.pack(serial, ScaramuzzaModel(m.u0, m.v0, m.k, m.s, m.a, 640, 480), meta)),
        ("reserved", 0x0A, pb.pack(serial, m, meta, reserved=1)),
        ("u0_outside", 0x0A, pb.pack(serial, m.with_params([400.0, *m.params[1:]]), meta)),
        ("v0_nan", 0x0A, pb.pack(serial, m.with_params([m.u0, float("nan"), *m.params[2:]]), meta)),
        ("k_small", 0x0A, pb.pack(serial, m.with_params([m.u0, m.v0, 0.3, *m.params[3:]]), meta)),
        ("s_large", 0x0A, pb.pack(serial, m.with_params([m.u0, m.v0, m.k, 0.9, *m.params[4:]]), meta)),
        ("a0_negative", 0x0A, pb.pack(serial, m.with_params([*m.params[:4], -m.a[0], *m.a[1:]]), meta)),
        ("a2_inf", 0x0A, pb.pack(serial, m.with_params([*m.params[:5], float("inf"), *m.a[2:]]), meta)),
        ("mre_negative", 0x0A, pb.pack(serial, m, pb.CalibrationMeta(meta.calib_time_unix_s, meta.station_id,
                                                                     meta.run_id, -0.1, meta.station_sw_version))),
        ("time_negative", 0x0A, pb.pack(serial, m, pb.CalibrationMeta(-5, meta.station_id, meta.run_id,
                                                                      meta.mre_px, meta.station_sw_version))),
        ("station_ctrl_char", 0x0B, reseal(patch(good, mm + 8, b"ST\x01"))),
        ("run_id_after_nul", 0x0B, reseal(patch(good, mm + 24 + 30, b"X"))),
        ("serial_empty", 0x06, pb.pack("", m, meta)),
        ("shape", 0x0C, pb.pack(serial, m.with_params([*m.params[:4], m.a[0], 0.02, *m.a[2:]]), meta)),
    ]
    return [f"bad {code} {what} {data.hex()}" for what, code, data in cases]


def main() -> None:
    rng = np.random.default_rng(20231105)
    meta = pb.CalibrationMeta(1765500000, "ST-01", "run-2026-12-12-0001", 0.0873, "irhs-0.1.0")
    cases = [
        ("table2", "IRHS-0001", TABLE2_TRUE_INTRINSICS),
        ("equidist_n5", "IRHS-0002", fit_equidistant(5, 190.3, 141.7, 0.998, -0.003)),
        ("equidist_n8", "IRHS-0003", fit_equidistant(8, 192.25, 144.0, 1.0, 0.0)),
        ("pinhole_n1", "IRHS-0004", ScaramuzzaModel(191.5, 143.5, 1.0, 0.0, (400.0,))),
    ]
    lines = ["# golden vectors v1: generated by firmware/tests/gen_golden.py; do not edit by hand"]
    for name, serial, m in cases:
        lines += case_lines(name, serial, m, meta, rng)
        if name == "table2":
            lines += bad_lines(serial, m, meta)
        lines.append("end")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT.relative_to(ROOT)}: {len(lines)} lines")


if __name__ == "__main__":
    main()
