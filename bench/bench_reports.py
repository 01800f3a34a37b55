"""Benchmark: time to generate one unit's reports from the store (goal <= 5 s per unit).

Writes a stored batch (a passing unit, a verification FAIL, a thermal FAIL) with the station's
engine and store into a temporary directory (tests/reports/fakerun.py: the paper's 684-pose plan,
real three-step calibration), then renders each unit's reports REPEAT times from disk and prints
the medians: the certificate (HTML + PDF, six plots) and every format (html, pdf, json, junit,
csv, ocam), plus the batch report.

    .venv/bin/python bench/bench_reports.py [--repeat 5]
    .venv/bin/python bench/bench_reports.py --runs-dir runs     # also time the runs stored there
                                                               # (e.g. by `make demo`), read-only
                                                               # outputs go to a temp directory
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reports import generate  # noqa: E402
from reports.source import load_run  # noqa: E402
from tests.reports.fakerun import write_batch  # noqa: E402

GOAL_S = 5.0


def _median_s(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def _bench_existing(runs_dir: Path, repeat: int) -> None:
    db = runs_dir / "station.sqlite"
    dirs = sorted(p.parent for p in runs_dir.glob("*/record.json"))
    print(f"stored runs in {runs_dir}: {len(dirs)}")
    with tempfile.TemporaryDirectory() as out:
        for d in dirs:
            data = load_run(d)
            obs = data.table("observations")
            n = len(obs["u"]) if obs is not None else 0
            o = Path(out) / d.name
            cert = _median_s(lambda: generate.render_run(d, ["html", "pdf"], db, o), repeat)
            full = _median_s(lambda: generate.render_run(d, generate.RUN_FORMATS, db, o), repeat)
            oc = data.record.outcome.value if data.record.outcome else "-"
            print(f"{data.record.dut_id:12s} {oc:8s} {n:6d} points  html+pdf {cert:.3f} s  "
                  f"all formats {full:.3f} s")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="renders per unit (default 5)")
    ap.add_argument("--runs-dir", type=Path,
                    help="also time every run stored in DIR (reports written to a temp dir)")
    args = ap.parse_args(argv)
    if args.runs_dir is not None:
        _bench_existing(args.runs_dir, args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        b = write_batch(root, [("SN2001", None), ("SN2002", "verify_offset"), ("SN2003", "thermal")])
        print(f"stored batch of 3 units in {time.perf_counter() - t0:.2f} s")
        generate.render_run(b["runs_dir"] / b["run_ids"][0], ["html", "pdf"])  # warm imports
        print(f"{'unit':8s} {'outcome':8s} {'points':>6s} {'html+pdf (s)':>13s} {'all formats (s)':>16s}")
        worst = 0.0
        for run_id in b["run_ids"]:
            d = b["runs_dir"] / run_id
            data = load_run(d)
            obs = data.table("observations")
            n = len(obs["u"]) if obs is not None else 0
            cert = _median_s(lambda: generate.render_run(d, ["html", "pdf"], b["db"]), args.repeat)
            full = _median_s(lambda: generate.render_run(d, generate.RUN_FORMATS, b["db"]), args.repeat)
            worst = max(worst, full, cert)
            print(f"{data.record.dut_id:8s} {data.record.outcome.value:8s} {n:6d} {cert:13.3f} {full:16.3f}")
        bt = _median_s(lambda: generate.render_batch(b["batch_id"], b["db"], b["runs_dir"]),
                       max(1, args.repeat // 2))
        print(f"batch report (3 units, all batch formats): median {bt:.3f} s")
        print(f"median time per unit report (worst unit and format set): {worst:.3f} s "
              f"(goal <= {GOAL_S:.0f} s: {'met' if worst <= GOAL_S else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
