"""Calibration core benchmarks: prints the issue-2 acceptance figures.

    .venv/bin/python bench/bench_calibration.py            # everything (Fig. 8: 20 x 200 runs)
    .venv/bin/python bench/bench_calibration.py --quick    # Fig. 8 with 20 runs per level

1. noise-free Table 2 data: relative error of the recovered intrinsics, MRE;
2. speed: median time of one full three-step calibration of the Table 2 set (665 points) with
   our solver (dense LM on the normal equations, fused analytic residual + Jacobian) and, in the
   same run, the same three steps with scipy.optimize.least_squares: 'lm' (MINPACK) with our
   analytic Jacobian, and '2-point' finite differences of the same (fused) residual with 'lm' and
   with scipy's default 'trf', and with 'lm' of the residual computed through the public model
   API (Extrinsics -> Eq. 3 -> model.project, as a numerical-Jacobian user would write it); the
   ratios;
3. Fig. 8: mean optimal RRE vs the limit sigma sqrt(p/(2n)) at every sigma, converged runs, time
   (process pool of --workers, default 2);
4. OCamCalib files: project vs exact world2cam (px) and unproject vs cam2world over the image;
5. the basin of convergence from perturbed initial guesses; how often order selection finds N.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "calibration"))

from host.calibration.estimator import CalibrationOptions, calibrate, kernel_available  # noqa: E402
from host.calibration.fig8 import parse_sigmas, run_fig8  # noqa: E402
from host.calibration.models import TABLE2_TRUE_INTRINSICS  # noqa: E402
from host.calibration.obsio import load_model  # noqa: E402
from host.calibration.simulation import simulate  # noqa: E402


def bench_noise_free():
    _, clean = simulate(0.0, 0)
    res = calibrate(clean)
    rel = np.abs(res.intrinsics.params / TABLE2_TRUE_INTRINSICS.params - 1.0)
    print("== noise-free Table 2 data")
    for name, r in zip(res.intrinsics.param_names, rel):
        print(f"   {name:>3}: relative error {r:.2e}")
    print(f"   max relative error {rel.max():.2e} (goal <= 1e-6), MRE {res.mre_px:.2e} px "
          f"(goal < 1e-6), converged {res.converged}")
    return rel.max() <= 1e-6 and res.mre_px < 1e-6


def _median_time(obs, options, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = calibrate(obs, options=options)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), res


SOLVERS = (   # label, options; the first is ours (the default), the others run the same steps
    ("ours", CalibrationOptions()),
    ("ours numpy kernel", CalibrationOptions(kernel="numpy")),   # "C": the default kernel (auto)
    ("scipy lm analytic", CalibrationOptions(method="lm")),
    ("scipy lm 2-point model-API", CalibrationOptions(method="lm", jacobian="2-point-model")),
    ("scipy lm 2-point fused numpy", CalibrationOptions(method="lm", jacobian="2-point",
                                                        kernel="numpy")),
    ("scipy lm 2-point fused C", CalibrationOptions(method="lm", jacobian="2-point")),
    ("scipy trf 2-point fused C", CalibrationOptions(method="trf", jacobian="2-point")),
)


def bench_speed(repeats: int, seeds: int):
    """Median time of one full three-step calibration per solver over the noise-free set and
    ``seeds`` sigma = 1 px sets, measured interleaved (round robin over the solvers) so that
    load changes of the shared machine hit all of them alike."""
    print("== speed: one full three-step calibration of the Table 2 set")
    print(f"   load average before: {os.getloadavg()[0]:.2f} (2 cores shared)")
    calibrate(simulate(0.0, 0)[1])   # warm-up (imports, caches)
    cases = [("noise-free", simulate(0.0, 0)[1])] + [
        (f"sigma 1 px seed {s}", simulate(1.0, 1000 + s)[0]) for s in range(seeds)]
    reps = {"ours": repeats, "ours numpy kernel": repeats, "scipy lm analytic": repeats}
    times = {lab: {c: [] for c, _ in cases} for lab, _ in SOLVERS}
    results = {}
    for rnd in range(repeats):
        for cname, obs in cases:
            for lab, opt in SOLVERS:
                if rnd >= reps.get(lab, max(1, repeats // 3)):
                    continue
                t0 = time.perf_counter()
                results[lab, cname] = calibrate(obs, options=opt)
                times[lab][cname].append(time.perf_counter() - t0)
    med = {lab: {c: statistics.median(v) for c, v in d.items()} for lab, d in times.items()}
    labels = [lab for lab, _ in SOLVERS]
    print("   median ms per data set (ratio = solver / ours):")
    print("   columns: " + ", ".join(f"[{i}] {lab}" for i, lab in enumerate(labels)))
    print(f"   {'data':<20} {'n':>4} " + " ".join(f"{'[' + str(i) + ']':>18}" for i in range(len(labels)))
          + "  same MRE")
    for cname, obs in cases:
        cells = [f"{1e3 * med[lab][cname]:>9.1f}" + (
            f" ({med[lab][cname] / med['ours'][cname]:>5.1f}x)" if lab != "ours" else " " * 9)
            for lab in labels]
        ref = results["scipy lm analytic", cname].mre_px
        same = all(abs(results[lab, cname].mre_px - ref) <= 1e-3 * max(ref, 1e-9) for lab in labels)
        print(f"   {cname:<20} {len(obs):>4} " + " ".join(cells) + f"  {same}")
    overall = {lab: statistics.median(med[lab].values()) for lab in labels}
    print("   median over the data sets: " + ", ".join(
        f"{lab} {1e3 * overall[lab]:.1f} ms" for lab in labels))
    ratio = {lab: overall[lab] / overall["ours"] for lab in labels}
    goal = ratio["scipy lm 2-point model-API"]
    print(f"   ours {1e3 * overall['ours']:.1f} ms (goal <= 30 ms), compiled kernel "
          f"{'built' if kernel_available() else 'NOT built (numpy reference)'}")
    print(f"   the same three steps with scipy 'lm' + '2-point' finite differences of the residual "
          f"written through the public model API / ours: {goal:.1f}x (goal >= 20x)")
    print(f"   (finite differences of our own fused residual, numpy / compiled: "
          f"{ratio['scipy lm 2-point fused numpy']:.1f}x / {ratio['scipy lm 2-point fused C']:.1f}x; "
          f"scipy 'trf' (least_squares' default) + '2-point' of the compiled one: "
          f"{ratio['scipy trf 2-point fused C']:.1f}x; scipy 'lm' with our analytic Jacobian: "
          f"{ratio['scipy lm analytic']:.1f}x; ours with the numpy kernel: "
          f"{ratio['ours numpy kernel']:.2f}x)")
    print(f"   load average after: {os.getloadavg()[0]:.2f}")
    return overall["ours"] <= 0.030 and goal >= 20.0, overall


def bench_poor_guesses(trials: int = 50):
    """Basin of convergence: the sigma = 0.5 px Table 2 set calibrated from guesses perturbed
    around Table 2's (targets +-1 x scale, camera offset +-0.5 x scale, alpha/beta +-5 deg x
    scale, phi +-20 deg x scale, u0/v0 +-10 px x scale, f +-10 % x scale; Gaussian, 1 sigma).
    Reached = converged with an MRE within 5 % of the fit from Table 2's guess."""
    from host.calibration.simulation import CalibrationGuess

    print(f"== poor initial guesses: {trials} perturbed guesses per scale (sigma = 0.5 px data)")
    rng = np.random.default_rng(7)
    obs = simulate(0.5, 3)[0]
    ref = calibrate(obs).mre_px
    for scale in (0.5, 1.0, 2.0, 4.0, 6.0, 8.0):
        reached = flagged = wrong = 0
        for _ in range(trials):
            g = CalibrationGuess(
                targets=np.array([[0.0, 0.0, 10.0]] * 3) + rng.normal(0, scale, (3, 3)),
                camera_xyz=np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.5 * scale, 3),
                alpha_deg=rng.normal(0, 5 * scale), beta_deg=rng.normal(0, 5 * scale),
                phi_deg=180 + rng.normal(0, 20 * scale), u0=192 + rng.normal(0, 10 * scale),
                v0=144 + rng.normal(0, 10 * scale), f_mm=2.3 * (1 + rng.normal(0, 0.1 * scale)))
            r = calibrate(obs, g)
            if r.converged and r.mre_px < 1.05 * ref:
                reached += 1
            elif not r.converged:
                flagged += 1
            else:
                wrong += 1
        print(f"   scale {scale:>3}: reached {reached}/{trials}, not converged (reported) "
              f"{flagged}, converged elsewhere (MRE > 1.05 x) {wrong}")


def bench_order_selection(seeds: int = 20):
    """How often select_order (held-out poses, one-standard-error rule) picks Table 2's true
    N = 4, for both axis orders of the pose plan."""
    import collections
    from dataclasses import replace

    from host.calibration.estimator import select_order
    from host.calibration.simulation import TABLE2_TRUE_EXTRINSICS

    print(f"== order selection by held-out poses (truth N = 4, {seeds} data sets each)")
    for axis in ("printed", "physical"):
        for sigma in (0.1, 0.5, 1.0):
            chosen = collections.Counter()
            for seed in range(seeds):
                obs = simulate(sigma, 500 + seed, extrinsics=replace(
                    TABLE2_TRUE_EXTRINSICS, axis_order=axis))[0]
                chosen[select_order(obs, options=CalibrationOptions(axis_order=axis)).chosen] += 1
            print(f"   {axis:<8} plan, sigma {sigma:.1f} px: chosen N "
                  + ", ".join(f"{n}: {c}" for n, c in sorted(chosen.items())))


def bench_fig8(runs: int, workers: int, sigmas: str):
    sig = parse_sigmas(sigmas)
    print(f"== Fig. 8: {len(sig)} levels x {runs} runs, {workers} worker processes")
    table = run_fig8(sig, runs=runs, seed=0, workers=workers)
    print(f"   n = {table['n_points']} points, p = {table['p']} parameters")
    print(f"   {'sigma':>5} {'optimal':>8} {'prelim':>8} {'limit':>8} {'ratio':>6} {'conv':>7} "
          f"{'med ms':>7}")
    ok = True
    for i, s in enumerate(table["sigmas"]):
        ratio = table["ratio_to_limit"][i]
        conv = table["converged"][i]
        ok &= abs(ratio - 1.0) <= 0.05 and conv == runs
        print(f"   {s:>5.2f} {table['rre_optimal'][i]:>8.4f} {table['rre_preliminary'][i]:>8.4f} "
              f"{table['rre_limit'][i]:>8.4f} {ratio:>6.3f} {conv:>3}/{runs:<3} "
              f"{1e3 * table['median_calibration_s'][i]:>7.1f}")
    worst = max(abs(r - 1.0) for r in table["ratio_to_limit"])
    print(f"   worst |ratio - 1| = {worst:.3f} (goal <= 0.05); all converged: "
          f"{all(c == runs for c in table['converged'])}; total {table['total_time_s']:.1f} s "
          f"(goal <= 180 s for 20 x 200 on 2 cores)")
    return ok, table


def bench_ocam():
    from calib_reference import OCAM_FILES, image_grid, ocam_cam2world, ocam_world2cam_exact

    print("== OCamCalib files: ours vs OCamCalib's exact world2cam / cam2world over the image")
    ok = True
    for f in OCAM_FILES:
        m = load_model(f)
        uv = image_grid(m.width, m.height, 41)
        args = (m.ss, m.xc, m.yc, m.c, m.d, m.e)
        rays = ocam_cam2world(uv[:, ::-1], *args)
        e_un = float(np.max(np.abs(m.unproject(uv) - rays)))
        ref = ocam_world2cam_exact(rays, *args)
        ours = m.project(rays)[0]
        okr = np.isfinite(ref).all(1)
        e_pr = float(np.max(np.abs(ours[okr][:, ::-1] - ref[okr])))
        ok &= e_pr < 1e-6 and e_un < 1e-9
        print(f"   {f.name[:48]:<48} {m.width}x{m.height}: project {e_pr:.1e} px (goal 1e-6), "
              f"unproject {e_un:.1e} (goal 1e-9), {okr.sum()} pixels")
    return ok


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="Fig. 8 with 20 runs per level")
    ap.add_argument("--runs", type=int, default=None, help="Fig. 8 runs per level (default 200)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sigmas", default="0.1:2.0:0.1")
    ap.add_argument("--repeats", type=int, default=9, help="timing repeats per data set")
    ap.add_argument("--seeds", type=int, default=6, help="noisy data sets in the speed test")
    ap.add_argument("--no-fig8", action="store_true")
    a = ap.parse_args(argv)
    runs = a.runs or (20 if a.quick else 200)
    results = {"noise-free": bench_noise_free()}
    results["speed <= 30 ms and >= 20x"], _ = bench_speed(a.repeats, a.seeds)
    results["ocamcalib"] = bench_ocam()
    bench_poor_guesses()
    bench_order_selection()
    if not a.no_fig8:
        results["fig8"], _ = bench_fig8(runs, a.workers, a.sigmas)
    print("== summary: " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in results.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
