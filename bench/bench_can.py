"""CAN frame-readout bench: the real sensor driver (drivers/sensor_can.py) against the simulated unit
(drivers/sim/sensor_slcan.py, firmware library inside) over slcan on loopback TCP, ISO-TP and UDS.

For a full frame (384 x 288 x 2 bytes) and a windowed capture (3 windows of 24 x 24 px, the station's
read-out around the predicted spots) it prints, per bus configuration:

* the bytes on the bus per captured frame: CAN frames (both directions: requests, flow control,
  responses), their data bytes (ISO-TP PCI and 0xCC padding included), and the image bytes;
* the bus time per captured frame with worst-case bit stuffing, as the simulator spends it on the
  virtual clock (classic CAN 1 Mbit/s; CAN FD 1 Mbit/s arbitration + 2 Mbit/s data phase, 64-byte
  frames), and the same frame counts timed analytically for both buses;
* wall time of the round trip (capture routine + RequestUpload + TransferData + RequestTransferExit)
  through the stack, median of N, and the throughput of image bytes per wall second, over
  pyserial's socket:// and the buffered bufsocket:// handler.

    .venv/bin/python bench/bench_can.py [--full N] [--windowed N]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers import registry  # noqa: E402
from drivers.can_bus import frame_time_s  # noqa: E402
from drivers.interfaces import Window  # noqa: E402
from drivers.sim.launcher import start_simulators  # noqa: E402

WINDOWS = [Window(100, 60, 24, 24), Window(220, 90, 24, 24), Window(160, 200, 24, 24)]
BUSES = {
    "classic CAN 1 Mbit/s": {"bitrate": 1_000_000, "fd": False, "data_bitrate": None},
    "CAN FD 1/2 Mbit/s": {"bitrate": 1_000_000, "fd": True, "data_bitrate": 2_000_000},
}


def measure(sensor, sim, windows, n):
    """(median wall s, CAN frames, data bytes, bus time s, image bytes) per capture; the unit's
    counters come through the simulator host's control channel (its ``device`` op)."""
    s0 = sim.control.device("sensor", "state")["stats"]
    walls = []
    image = 0
    for _ in range(n):
        t0 = time.perf_counter()
        fr = sensor.capture(windows)
        walls.append(time.perf_counter() - t0)
        image = fr.pixels.nbytes if fr.pixels is not None else sum(p.nbytes for p in fr.window_pixels)
    s1 = sim.control.device("sensor", "state")["stats"]
    frames = (s1["frames_tx"] + s1["frames_rx"] - s0["frames_tx"] - s0["frames_rx"]) / n
    data = (s1["bytes_tx"] + s1["bytes_rx"] - s0["bytes_tx"] - s0["bytes_rx"]) / n
    bus = (s1["bus_time_s"] - s0["bus_time_s"]) / n
    return statistics.median(walls), frames, data, bus, image


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", type=int, default=3, help="full-frame captures per configuration (default 3)")
    ap.add_argument("--windowed", type=int, default=50, help="windowed captures per configuration (default 50)")
    args = ap.parse_args()
    rows = []
    for bus_name, bus in BUSES.items():
        dev = {"kind": "sensor_slcan", "name": "sensor", "serial": "IRHS-BENCH-01", "heartbeat": False, **bus}
        with start_simulators({"time_scale": 0, "devices": [dev]}) as sim:
            ep = sim.endpoint("sensor")
            for url_key in ("url", "socket_url"):
                settings = {"interface": "slcan", "channel": ep[url_key], "key_source": "demo",
                            "p2_timeout_s": 5.0, **{k: v for k, v in bus.items() if v is not None}}
                with registry.create("sensor", "uds_can", settings) as sensor:
                    sensor.enter_session("extended")
                    sensor.capture(WINDOWS)                   # warm-up (render caches, first session)
                    n_full = args.full if url_key == "url" else 1
                    n_win = args.windowed if url_key == "url" else max(5, args.windowed // 5)
                    for label, wins, n in (("full frame", None, n_full), ("3 windows 24x24", WINDOWS, n_win)):
                        wall, frames, data, bus_s, image = measure(sensor, sim, wins, n)
                        rows.append((bus_name, ep[url_key].split("://")[0], label, n, frames, data, image,
                                     bus_s, wall))
    print("CAN frame readout through drivers/sensor_can.py -> slcan/TCP -> simulated unit (firmware lib)")
    print(f"{'bus':22} {'url':9} {'capture':16} {'n':>3} {'CAN frames':>10} {'data B':>9} {'image B':>8} "
          f"{'bus ms':>8} {'wall ms':>8} {'image kB/s':>10}")
    for bus_name, scheme, label, n, frames, data, image, bus_s, wall in rows:
        print(f"{bus_name:22} {scheme:9} {label:16} {n:3d} {frames:10.0f} {data:9.0f} {image:8d} "
              f"{bus_s * 1e3:8.2f} {wall * 1e3:8.2f} {image / wall / 1e3:10.1f}")
    # analytic bus time of the classic-CAN frame counts, and of the same image on CAN FD
    print("\nbus time per capture (worst-case stuffing), from the measured frame counts:")
    classic = {r[2]: r for r in rows if r[0].startswith("classic") and r[1] == "bufsocket"}
    fd = {r[2]: r for r in rows if r[0].startswith("CAN FD") and r[1] == "bufsocket"}
    t8 = frame_time_s(8, 1_000_000)
    t64 = frame_time_s(64, 1_000_000, fd=True, data_bitrate=2_000_000)
    for label in classic:
        c, f = classic[label], fd[label]
        print(f"  {label:16} classic 1 Mbit/s: {c[4]:7.0f} frames x {t8 * 1e6:.0f} us = {c[4] * t8 * 1e3:8.2f} ms"
              f" (simulator {c[7] * 1e3:.2f} ms) | CAN FD 2 Mbit/s data: {f[4]:6.0f} frames, "
              f"simulator {f[7] * 1e3:.2f} ms (<= {f[4] * t64 * 1e3:.2f} ms at 64 B/frame), "
              f"ratio {c[7] / f[7]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
