"""Firmware benchmarks: cost of one cam2world / world2cam call on the host, the same through the UDS
routines via ctypes, the exhaustive power-cut count, and the 10M-PDU fuzz run (sanitized build).

    .venv/bin/python bench/bench_firmware.py [--fuzz-pdus N] [--skip-fuzz]

Needs `make firmware` (firmware/build: ASan+UBSan tests; firmware/build-lib: release library and
bench_camera). Prints its figures; exits 2 if a build product is missing.
"""
from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BUILD = ROOT / "firmware" / "build"
BUILD_LIB = ROOT / "firmware" / "build-lib"
GOLDEN = ROOT / "firmware" / "tests" / "golden" / "vectors_v1.txt"


def need(path: Path) -> Path:
    if not path.is_file():
        print(f"bench_firmware: {path.relative_to(ROOT)} missing: run `make firmware` first", file=sys.stderr)
        raise SystemExit(2)
    return path


def run(cmd: list[str]) -> tuple[str, float]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    dt = time.perf_counter() - t0
    if out.returncode != 0:
        print(out.stdout + out.stderr, file=sys.stderr)
        raise SystemExit(f"bench_firmware: {' '.join(cmd)} failed with code {out.returncode}")
    return out.stdout, dt


def bench_camera() -> None:
    print("== camera model, one call on the host (CMake Release build, -O3; Table 2 model N=4, "
          "rays 0..95 deg; median of 15 x 200k calls)")
    rows = {}
    for exe in ("bench_camera", "bench_camera_float"):
        text, _ = run([str(need(BUILD_LIB / exe)), "200000", "15"])
        for line in text.splitlines():
            build, fn, _, ns, _, tsc = line.split()
            rows[(build, fn)] = (float(ns), float(tsc))
            print(f"  {build:6s} {fn:9s}: {float(ns):7.1f} ns/call  {float(tsc):7.1f} TSC ticks/call")
    d, f = rows[("double", "world2cam")], rows[("double", "cam2world")]
    print(f"  ratio world2cam / cam2world (double): {d[0] / f[0]:.1f}x; "
          f"double / float world2cam: {d[0] / rows[('float', 'world2cam')][0]:.2f}x")


def bench_routines() -> None:
    from drivers.sim import fwlib
    from host import paramblock as pb
    from host.calibration.models import TABLE2_TRUE_INTRINSICS as m

    unit = fwlib.FirmwareUnit("IRHS-0001")
    block = pb.encode("IRHS-0001", m, pb.CalibrationMeta(0, "ST", "bench", 0.1, "bench"))
    unit.handle(bytes.fromhex("1002"))
    seed = unit.handle(bytes.fromhex("2701"))[2:]
    unit.handle(bytes.fromhex("2702") + fwlib.hmac_sha256(fwlib.DEMO_KEY, seed))
    unit.handle(bytes.fromhex("2efd01") + block)
    assert unit.handle(bytes.fromhex("31010201"))[0] == 0x71
    rng = np.random.default_rng(1)
    th, ph = np.radians(rng.uniform(0, 95, 128)), rng.uniform(-np.pi, np.pi, 128)
    X = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    req = bytes.fromhex("31010203") + bytes([128]) + X.astype("<f8").tobytes()
    times = []
    for _ in range(50):
        t0 = time.perf_counter()
        unit.handle(req)
        times.append(time.perf_counter() - t0)
    print(f"== world2cam routine 0x0203 via ctypes, 128 points per PDU: "
          f"{statistics.median(times) * 1e6:.1f} us/PDU median, {statistics.median(times) / 128 * 1e9:.0f} ns/point")


def bench_powercut() -> None:
    text, dt = run([str(need(BUILD / "test_powercut")), str(GOLDEN)])
    line = next(ln for ln in text.splitlines() if ln.startswith("power-cut:"))
    print(f"== exhaustive power cut (ASan+UBSan build): {line[len('power-cut: '):]} [{dt:.1f} s]")


def bench_fuzz(n: int) -> None:
    exe = need(BUILD / "test_fuzz")
    print(f"== fuzz: {n} PDUs through the ASan+UBSan build ...", flush=True)
    text, dt = run([str(exe), str(GOLDEN), str(n), "20231105"])
    line = next(ln for ln in text.splitlines() if ln.startswith("fuzz:"))
    bad = int(re.search(r"(\d+) invariant violations", line).group(1))
    print(f"  {line[len('fuzz: '):]}")
    print(f"  wall time {dt:.1f} s ({dt / n * 1e6:.2f} us/PDU with sanitizers); violations: {bad}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fuzz-pdus", type=int, default=10_000_000, help="PDUs of the fuzz run (default 10M)")
    ap.add_argument("--skip-fuzz", action="store_true", help="leave the fuzz run out")
    args = ap.parse_args()
    bench_camera()
    bench_routines()
    bench_powercut()
    if not args.skip_fuzz:
        bench_fuzz(args.fuzz_pdus)


if __name__ == "__main__":
    main()
