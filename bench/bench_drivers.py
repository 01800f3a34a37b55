"""Benchmark: the table and heater drivers against the simulator host (loopback, time_scale 0).

Prints, per driver: median round trip of one status/read request, the paper's 684-pose sweep
(omega_x 0..90 step 5 x omega_z 0..350 step 10, serpentine) in wall time through the driver and
in virtual time (what the real table would take with the simulator's default axis limits), and
the heater warm-up time to 0.5 C of equilibrium on the virtual clock.

    .venv/bin/python bench/bench_drivers.py [--poses N]
"""
from __future__ import annotations

import argparse
import statistics
import time

from drivers import registry
from drivers.sim.launcher import start_simulators


def _median_ms(fn, n=200):
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def _plan(limit=None):
    poses = []
    for i, x in enumerate(range(0, 91, 5)):
        zs = list(range(0, 351, 10))
        for z in (zs if i % 2 == 0 else zs[::-1]):
            poses.append((float(x), float(z)))
    return poses[:limit] if limit else poses


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=None, help="only the first N poses of the plan")
    args = ap.parse_args()
    plan = _plan(args.poses)
    with start_simulators({"time_scale": 0}) as sim:
        print(f"table drivers, {len(plan)} poses")
        print(f"{'driver':12s} {'status rtt ms':>14s} {'sweep wall s':>13s} {'ms/pose':>8s} {'sweep virtual s':>16s}")
        for dev, buffered in (("table_tcp", False), ("table_rtu", False), ("table_rtu", True),
                              ("table_ascii", False)):
            sim.control.reset()
            role, drv, st = sim.driver_settings(dev, buffered=buffered)
            drv = drv + (" buf" if buffered else "")
            with registry.create(role, drv.split()[0], st) as tb:
                tb.home(30)
                rtt = _median_ms(tb.status)
                t0_v, t0 = sim.control.now_s(), time.perf_counter()
                for x, z in plan:
                    tb.move_to(x, z)
                    tb.wait_in_position(60)
                wall = time.perf_counter() - t0
                virt = sim.control.now_s() - t0_v
            print(f"{drv:12s} {rtt:14.2f} {wall:13.2f} {wall / len(plan) * 1e3:8.2f} {virt:16.1f}")
        print("\nheater drivers (3 channels, 24 V on 12 ohm plates, tau 240 s)")
        print(f"{'driver':12s} {'read() ms':>10s} {'set_output ms':>14s} {'warm-up virtual s':>18s}")
        for dev, buffered in (("supply_scpi", False), ("supply_rd60xx", False), ("supply_rd60xx", True)):
            sim.control.reset()
            role, drv, st = sim.driver_settings(dev, buffered=buffered)
            label = drv + (" buf" if buffered else "")
            with registry.create(role, drv, st) as hs:
                for ch in hs.channels:
                    hs.set_protection(ch, 26.0, 2.5)
                rd = _median_ms(lambda: hs.read(2), 100)
                so = _median_ms(lambda: hs.set_output(1, 24.0, 2.2), 100)
                for ch in hs.channels:
                    hs.set_output(ch, 24.0, 2.2)
                    hs.output_on(ch)
                res = sim.control.settle_heaters(tol_c=0.5)
                temps = [sim.control.state()["heaters"][str(c)]["temp_c"] for c in (1, 2, 3)]
                hs.all_off()
            print(f"{label:12s} {rd:10.2f} {so:14.2f} {res['advanced_s']:18.1f}   temps {', '.join(f'{t:.1f}' for t in temps)} C")


if __name__ == "__main__":
    main()
