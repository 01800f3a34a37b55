"""Detection bench: rendered frames over the paper's whole pose plan -> each detector -> errors.

For the Table 2 truth (printed offset form) and the pose plan X 0..90 by 5, Z 0..350 by 10 (684
poses), at default realism (host.frames.RenderSettings()), prints for each method:
  RMS and max centre error against the rendered truth (the exact projection of the disc centre),
  the mean bias, the error as a function of pixel phase (the S-curve: mean and RMS per phase bin),
  found / matched / false-match counts, truncated spots wrongly accepted, median ms per frame;
the Cramer-Rao bound of the centre for the rendered spots and noise and each method's ratio to it;
and the end-to-end result: detected points -> host.calibration.estimator.calibrate -> RRE (Eq. 20)
of the calibrated model against the truth at the 665 true points.

Predictions for matching come from a ROUGH model (the truth perturbed: principal point 2-3 px off,
k = 1, s = 0, mount angles off by 0.3-0.5 deg, camera and targets off by 0.05 units), as the station
would have from the sensor type's nominal calibration and a site survey of the targets.

    .venv/bin/python bench/bench_detection.py [--glints N] [--every K] [--no-calibrate]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from host.calibration.models import TABLE2_TRUE_INTRINSICS  # noqa: E402
from host.calibration.simulation import (TABLE2_TRUE_EXTRINSICS, Extrinsics, Observations,  # noqa: E402
                                         observe, pose_plan)
from host.detection import DetectionConfig, ImageGeometry, detect, predict_targets  # noqa: E402
from host.frames import DEFAULT_TEMPS_C, RenderSettings, render_frame, spot_patches  # noqa: E402
from host.frames.radiometry import band_radiance  # noqa: E402
from host.frames.render import noise_sigma_counts  # noqa: E402

TRUTH_CAM = TABLE2_TRUE_INTRINSICS
TRUTH_EXT = TABLE2_TRUE_EXTRINSICS
ROUGH_CAM = TRUTH_CAM.with_params([193.0, 147.5, 1.0, 0.0, *TRUTH_CAM.a])
ROUGH_EXT = Extrinsics(TRUTH_EXT.targets + np.array([[0.05, -0.05, 0.0], [-0.05, 0.05, 0.05],
                                                     [0.05, 0.05, -0.05]]),
                       TRUTH_EXT.camera_xyz + 0.05, TRUTH_EXT.alpha_deg + 0.3,
                       TRUTH_EXT.beta_deg - 0.3, TRUTH_EXT.phi_deg + 0.5, TRUTH_EXT.offset_form)
METHODS = {  # name: (detect method, config changes)
    "paper": ("paper", {}),
    "default": ("default", {}),
    "default:window": ("default", {"refine": "window"}),
    "default:gaussfit": ("default", {"refine": "gaussian"}),
}
PHASE_BINS = np.linspace(-0.5, 0.5, 6)
TEMPS_C = DEFAULT_TEMPS_C


def predictions(wx, wz):
    return predict_targets(ROUGH_CAM, ROUGH_EXT, wx, wz)


def _embed(patch, col0, row0, shape):
    out = np.zeros(shape)
    r, c = patch.row0 - row0, patch.col0 - col0
    h, w = patch.counts.shape
    rr0, cc0 = max(r, 0), max(c, 0)
    rr1, cc1 = min(r + h, shape[0]), min(c + w, shape[1])
    out[rr0:rr1, cc0:cc1] = patch.counts[rr0 - r:rr1 - r, cc0 - c:cc1 - c]
    return out


def crb_px(wx, wz, settings, truths):
    """Cramer-Rao bound of (u, v) for each visible spot: Fisher information of the noise-free
    pixel values with nuisance amplitude and background plane, noise = temporal + fixed-pattern
    offset and gain + quantisation, per pixel. Returns {target: sqrt((var_u + var_v) / 2)}."""
    d = 0.02
    base, _ = spot_patches(TRUTH_CAM, TRUTH_EXT, TEMPS_C, wx, wz, settings)
    pu, _ = spot_patches(TRUTH_CAM.with_params(TRUTH_CAM.params + [d, 0, 0, 0, 0, 0, 0, 0]),
                         TRUTH_EXT, TEMPS_C, wx, wz, settings)
    pv, _ = spot_patches(TRUTH_CAM.with_params(TRUTH_CAM.params + [0, d, 0, 0, 0, 0, 0, 0]),
                         TRUTH_EXT, TEMPS_C, wx, wz, settings)
    s_t = noise_sigma_counts(settings)
    # the fixed-pattern gain multiplies the optical signal (background radiance included), not the
    # dark offset
    bg = settings.responsivity_counts * float(band_radiance(settings.ambient_c, settings.band_um))
    out = {}
    for t, b, a, c in zip(truths, base, pu, pv):
        if t.state != "visible" or b is None:
            continue
        c0, r0 = b.col0 - 2, b.row0 - 2
        shape = (b.counts.shape[0] + 4, b.counts.shape[1] + 4)
        mu, mu_u, mu_v = (_embed(p, c0, r0, shape) for p in (b, a, c))
        du = (mu_u - mu) / d
        dv = (mu_v - mu) / d
        rows, cols = np.mgrid[0:mu.shape[0], 0:mu.shape[1]]
        J = np.stack([du.ravel(), dv.ravel(), mu.ravel() / max(mu.max(), 1e-9),
                      np.ones(mu.size), cols.ravel() - cols.mean(), rows.ravel() - rows.mean()], 1)
        var = (s_t**2 + settings.fpn_offset_counts**2 + (settings.fpn_gain_rel * (mu + bg)) ** 2
               + 1.0 / 12.0).ravel()
        F = J.T @ (J / var[:, None])
        C = np.linalg.inv(F)
        out[t.target] = float(np.sqrt((C[0, 0] + C[1, 1]) / 2.0))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--glints", type=int, default=0, help="spurious reflections per target")
    ap.add_argument("--every", type=int, default=1, help="use every K-th pose (quick look)")
    ap.add_argument("--no-calibrate", action="store_true", help="skip the end-to-end calibration")
    ap.add_argument("--temps", nargs=3, type=float, default=DEFAULT_TEMPS_C, metavar="TEMP_C",
                    help="heater temperatures of D1..D3 (default 400 350 300)")
    ap.add_argument("--netd-k", type=float, default=RenderSettings().netd_k,
                    help="temporal noise as NETD, K (default 0.05)")
    ap.add_argument("--fpn-gain", type=float, default=RenderSettings().fpn_gain_rel,
                    help="residual fixed-pattern gain, relative sigma (default 0.005)")
    args = ap.parse_args(argv)

    global TEMPS_C
    TEMPS_C = tuple(args.temps)
    settings = RenderSettings(glints_per_target=args.glints, netd_k=args.netd_k,
                              fpn_gain_rel=args.fpn_gain)
    geometry = ImageGeometry.from_model(ROUGH_CAM, uncertainty_px=3.0)
    cfgs = {m: DetectionConfig(geometry=geometry).replace(**kw) for m, (_, kw) in METHODS.items()}
    wx_all, wz_all = pose_plan()
    poses = list(range(0, len(wx_all), args.every))
    stats = {m: {"err": [], "phase": [], "found": 0, "matched": 0, "false": 0, "trunc_acc": 0,
                 "near": 0, "ms": [], "obs": []} for m in METHODS}
    n_vis = n_trunc = n_near = 0
    n_spots = []
    pred_err = []
    crbs = []
    render_ms = []
    t_start = time.perf_counter()
    for i in poses:
        wx, wz = wx_all[i], wz_all[i]
        t0 = time.perf_counter()
        frame = render_frame(TRUTH_CAM, TRUTH_EXT, TEMPS_C, wx, wz, settings, seed=i)
        render_ms.append((time.perf_counter() - t0) * 1e3)
        pred = predictions(wx, wz)
        truth = frame.truth
        vis = [t for t in truth if t.state == "visible"]
        n_vis += len(vis)
        n_trunc += sum(t.state.startswith("truncated") for t in truth)
        n_near += sum(t.state == "near_edge" for t in truth)
        n_spots.append(sum(t.state != "not_imaged" for t in truth))
        for t in vis:
            if np.isfinite(pred[t.target - 1]).all():
                pred_err.append(np.hypot(*(pred[t.target - 1] - np.array(t.uv))))
        if vis:
            crbs.extend(crb_px(wx, wz, settings, truth).values())
        for m, (method, _) in METHODS.items():
            st = stats[m]
            t0 = time.perf_counter()
            res = detect(frame.pixels, method, pred, cfgs[m])
            st["ms"].append((time.perf_counter() - t0) * 1e3)
            matched = res.matched()
            for t in vis:
                if any(np.hypot(s.u - t.uv[0], s.v - t.uv[1]) < 1.0 for s in res.spots):
                    st["found"] += 1
                s = matched.get(t.target)
                if s is not None and np.hypot(s.u - t.uv[0], s.v - t.uv[1]) < 1.0:
                    st["matched"] += 1
                    e = (s.u - t.uv[0], s.v - t.uv[1])
                    st["err"].append(e)
                    st["phase"].append((t.uv[0] - np.round(t.uv[0]), t.uv[1] - np.round(t.uv[1])))
            for tg, s in matched.items():
                t = truth[tg - 1]
                if not (np.isfinite(t.uv[0]) and np.hypot(s.u - t.uv[0], s.v - t.uv[1]) < 1.0):
                    st["false"] += 1
                elif t.state.startswith("truncated"):
                    st["trunc_acc"] += 1
                elif t.state == "near_edge":
                    st["near"] += 1
                st["obs"].append((i, wx, wz, tg - 1, s.u, s.v))
    wall = time.perf_counter() - t_start

    sig = noise_sigma_counts(settings)
    crb = float(np.sqrt(np.mean(np.square(crbs)))) if crbs else float("nan")
    print(f"bench_detection: {len(poses)} poses, {n_vis} fully visible target spots, {n_near} near "
          f"an edge, {n_trunc} truncated; glints/target {args.glints}; temps {TEMPS_C} C")
    print(f"  noise: temporal {sig:.2f} counts (NETD {settings.netd_k * 1e3:.0f} mK), FPN offset "
          f"{settings.fpn_offset_counts} counts, gain {settings.fpn_gain_rel:.1%}")
    print(f"  render: median {np.median(render_ms):.2f} ms/frame; rough-model prediction error "
          f"median {np.median(pred_err):.2f} px, max {np.max(pred_err):.2f} px")
    print(f"  Cramer-Rao bound of the centre (per axis, RMS over visible spots): {crb:.4f} px")
    print()
    hdr = (f"  {'method':18s} {'RMS u':>7s} {'RMS v':>7s} {'RMS':>7s} {'max':>7s} {'bias u':>8s} "
           f"{'bias v':>8s} {'RMS/CRB':>8s} {'found':>6s} {'match':>6s} {'false':>6s} {'trunc':>6s} "
           f"{'near':>6s} {'ms':>6s}")
    print(hdr)
    rms_of = {}
    for m, st in stats.items():
        e = np.array(st["err"]).reshape(-1, 2)
        rms_uv = np.sqrt(np.mean(e**2, 0))
        rms = float(np.sqrt(np.mean(e**2)))
        rms_of[m] = rms
        print(f"  {m:18s} {rms_uv[0]:7.4f} {rms_uv[1]:7.4f} {rms:7.4f} {np.abs(e).max():7.4f} "
              f"{e[:, 0].mean():+8.4f} {e[:, 1].mean():+8.4f} {rms / crb:8.1f} "
              f"{st['found']:>6d} {st['matched']:>6d} {st['false']:>6d} {st['trunc_acc']:>6d} "
              f"{st['near']:>6d} {np.median(st['ms']):6.2f}")
    print(f"  (found/match: of the {n_vis} fully visible; false: matched to a wrong place; trunc: "
          f"truncated spots accepted, of {n_trunc}; near: near-edge spots matched, of {n_near}; "
          f"ms: median per frame)")
    print()
    print("  S-curve: error vs pixel phase (truth - nearest pixel centre), mean / RMS per bin, px")
    centers = 0.5 * (PHASE_BINS[1:] + PHASE_BINS[:-1])
    print(f"  {'method':18s} {'axis':4s} " + " ".join(f"{c:+13.1f}" for c in centers))
    for m, st in stats.items():
        e = np.array(st["err"]).reshape(-1, 2)
        ph = np.array(st["phase"]).reshape(-1, 2)
        for ax, name in ((0, "u"), (1, "v")):
            cells = []
            for lo, hi in zip(PHASE_BINS[:-1], PHASE_BINS[1:]):
                sel = (ph[:, ax] >= lo) & (ph[:, ax] < hi)
                x = e[sel, ax]
                cells.append(f"{x.mean():+.4f}/{np.sqrt(np.mean(x**2)):.4f}" if len(x) else "-")
            print(f"  {m:18s} {name:4s} " + " ".join(f"{c:>13s}" for c in cells))
    print()
    ratio = rms_of["default"] / rms_of["paper"]
    print(f"  goal: default RMS <= 0.5 x paper RMS: {ratio:.3f} x "
          f"({'met' if ratio <= 0.5 else 'NOT met'})")
    e = np.array(stats["default"]["err"])
    worst_bias = float(np.abs(e.mean(0)).max())
    print(f"  goal: no systematic bias > 0.01 px: worst mean bias {worst_bias:.4f} px "
          f"({'met' if worst_bias <= 0.01 else 'NOT met'})")
    sd = stats["default"]
    ok = sd["found"] == n_vis and sd["matched"] == n_vis and sd["false"] == 0 and sd["trunc_acc"] == 0
    print(f"  goal: every fully visible target found and matched, no false match: "
          f"{sd['matched']}/{n_vis}, false {sd['false']}, truncated accepted {sd['trunc_acc']} "
          f"({'met' if ok else 'NOT met'})")
    print(f"  goal: speed paper <= 1 ms, default <= 3 ms (median): "
          f"{np.median(stats['paper']['ms']):.2f} ms, {np.median(sd['ms']):.2f} ms "
          f"(95th percentile {np.percentile(stats['paper']['ms'], 95):.2f} ms, "
          f"{np.percentile(sd['ms'], 95):.2f} ms; frames with 3 spots: default median "
          f"{np.median([t for t, k in zip(sd['ms'], n_spots) if k == 3]):.2f} ms)")
    print(f"  wall time {wall:.1f} s")

    if args.no_calibrate:
        return 0
    end_to_end(stats, wx_all, wz_all)
    return 0


def end_to_end(stats, wx_all, wz_all):
    """Detected points -> OBS.csv -> `irhs calibrate` (Table 2 guesses) -> RESULT.json -> RRE of
    the calibrated model at the true points (Eq. 20)."""
    import subprocess
    import tempfile

    from host.calibration.obsio import format_obs_csv, parse_result_json

    clean = observe(TRUTH_CAM, TRUTH_EXT, wx_all, wz_all)
    print()
    print(f"  end-to-end: detected points -> OBS.csv -> irhs calibrate (Table 2 guesses) -> RRE at "
          f"the {len(clean)} true points (the paper: MRE 0.148 px on real frames)")
    with tempfile.TemporaryDirectory() as tmp:
        for m in ("paper", "default"):
            rows = np.array(stats[m]["obs"], float).reshape(-1, 6)
            obs = Observations(rows[:, 0].astype(int), rows[:, 1], rows[:, 2],
                               rows[:, 3].astype(int), rows[:, 4:6])
            obs_path, res_path = Path(tmp) / f"{m}.csv", Path(tmp) / f"{m}.json"
            obs_path.write_text(format_obs_csv(obs))
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "host.cli", "calibrate", str(obs_path),
                                "--out", str(res_path)], capture_output=True, text=True,
                               cwd=str(Path(__file__).resolve().parents[1]))
            dt = time.perf_counter() - t0
            if not res_path.exists():
                print(f"  {m:18s} irhs calibrate exit {r.returncode}: {r.stderr.strip()}")
                continue
            model, ex = parse_result_json(res_path.read_text(), str(res_path))
            X = ex.points_in_camera(clean.omega_x_deg, clean.omega_z_deg)
            uv_est = model.project(X[np.arange(len(clean)), clean.target_idx0])[0]
            d = clean.uv - uv_est
            rre = float(np.sqrt(np.nanmean(d * d)))
            mre = __import__("json").loads(res_path.read_text()).get("mre_px", float("nan"))
            print(f"  {m:18s} points {len(obs):4d}  MRE {mre:.4f} px  RRE {rre:.4f} px  "
                  f"exit {r.returncode}  ({dt:.1f} s)")


if __name__ == "__main__":
    sys.exit(main())
