"""The ``eol`` sequence: end-of-line verification of a unit already calibrated (no upload).

identify -> read the unit's active block (must be valid and bound to this serial) -> safe state ->
home -> heaters on -> thermal stability -> sweep (as calibrate: fit poses and held-out poses) ->
heaters off -> extrinsics fit with the UNIT's intrinsics fixed (the mount differs at every
mounting) on the fit poses -> verification by the unit on the held-out poses.

``verify_on_unit`` is also the calibrate sequence's verification: held-out spots detected on the
host, reprojection computed by the unit with its committed block (world2cam and cam2world)."""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from host.calibration.estimator import predict_uv
from host.calibration.geometry import ARCSEC_PER_RAD
from host.calibration.simulation import Extrinsics
from host.station.engine import Step
from host.station.record import Outcome
from sequences import common
from sequences.calibrate import acquisition_steps, captured_rows
from sequences.common import guess_of, observations_from_rows

NAME = "eol"


def steps() -> list[Step]:
    return [
        Step("identify", common.step_identify),
        Step("read_block", step_read_block),
        *acquisition_steps(),
        Step("extrinsics", step_extrinsics),
        Step("verify", step_verify),
        common.safe_end_step(),
    ]


def step_read_block(ctx):
    from drivers.interfaces import StoreStatus
    from host import paramblock

    state = ctx.hw.sensor.parameter_state()
    ctx.measure("unit_calibrated", 1.0 if state.status is StoreStatus.VALID else 0.0, units="bool",
                low=1.0, description=f"store: {state.status.value}")
    if state.status is not StoreStatus.VALID:
        ctx.fail("the unit has no valid parameter block (uncalibrated): run calibrate first",
                 "unit_calibrated")
    data = bytes(ctx.hw.sensor.read_active_block())
    try:
        blk = paramblock.decode(data)
        # the sensor's image size (the config), not the block's own: a block made for another
        # image format must not pass EOL
        paramblock.check(blk, ctx.record.dut_id, ctx.cfg.guess.width, ctx.cfg.guess.height)
    except paramblock.ParamBlockError as exc:
        ctx.measure("unit_block_valid", 0.0, units="bool", low=1.0, description=str(exc))
        ctx.fail(f"the unit's active block is refused: {exc}", "unit_block_valid")
    ctx.measure("unit_block_valid", 1.0, units="bool", low=1.0)
    ctx.state["unit_model"] = blk.model
    from sequences.upload import full_run_id

    ctx.step.data.update(block_crc32=blk.crc32, calibrated_by_run=blk.meta.run_id,
                         calibrated_by_run_full=full_run_id(ctx.engine.store, ctx.record.dut_id,
                                                            blk.meta.run_id),
                         calibration_mre_px=blk.meta.mre_px)


def fit_extrinsics(obs, intrinsics, cfg) -> Extrinsics:
    """Targets and mount by least squares with the intrinsics fixed (B_Z_D1 fixed for scale)."""
    g = guess_of(cfg)
    form = cfg.estimator.offset_form
    z1 = cfg.estimator.b_z_d1
    t0 = np.array(g.targets, float)
    t0[0, 2] = z1
    x0 = np.concatenate([[g.alpha_deg, g.beta_deg, g.phi_deg], g.camera_xyz,
                         np.delete(t0.ravel(), 2)])

    def unpack(x):
        tg = np.insert(x[6:], 2, z1).reshape(-1, 3)
        return Extrinsics(tg, x[3:6], x[0], x[1], x[2], form, cfg.estimator.axis_order)

    def fun(x):
        r = predict_uv(intrinsics, unpack(x), obs) - obs.uv
        return np.nan_to_num(r.ravel(), nan=1e3)

    sol = least_squares(fun, x0, method="lm", x_scale="jac", max_nfev=2000)
    return unpack(sol.x)


def step_extrinsics(ctx):
    obs = observations_from_rows(captured_rows(ctx.run_dir, "fit"))
    ex = fit_extrinsics(obs, ctx.state["unit_model"], ctx.cfg)
    r = predict_uv(ctx.state["unit_model"], ex, obs) - obs.uv
    mre = float(np.sqrt(np.nanmean(r * r)))
    ctx.state["extrinsics"] = ex
    ctx.record.summary["extrinsics_fit_mre_px"] = mre
    ctx.measure("extrinsics_fit_mre_px", mre, ctx.cfg.limits.fit_mre_px)


def step_verify(ctx):
    verify_on_unit(ctx, observations_from_rows(captured_rows(ctx.run_dir, "holdout")),
                   ctx.state["extrinsics"])


def verify_on_unit(ctx, obs, extrinsics: Extrinsics):
    """Compare held-out detections with the unit's own reprojection (its ACTIVE block)."""
    n = len(obs)
    lim = ctx.cfg.limits.verify_n_points
    m = ctx.measure("verify.n_points", n, lim)
    if m.outcome is not Outcome.PASS or n == 0:
        ctx.fail(f"only {n} held-out points to verify on (need {lim.low})", "verify.n_points")
    Xc = extrinsics.points_in_camera(obs.omega_x_deg, obs.omega_z_deg)      # (n, K, 3) per row
    X = Xc[np.arange(n), obs.target_idx0]                                     # (n, 3)
    sensor = ctx.hw.sensor
    uv_unit = np.asarray(sensor.world2cam(X), float).reshape(n, 2)
    rays = np.asarray(sensor.cam2world(obs.uv), float).reshape(n, 3)
    d = uv_unit - obs.uv
    err_px = np.hypot(d[:, 0], d[:, 1])
    want = X / np.linalg.norm(X, axis=1, keepdims=True)
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    ang = np.arccos(np.clip(np.sum(want * rays, axis=1), -1.0, 1.0)) * ARCSEC_PER_RAD
    ctx.run_dir.append_csv(
        "verification.csv",
        ["pose", "target", "u_meas", "v_meas", "u_unit", "v_unit", "err_px", "ang_err_arcsec"],
        [[int(p), int(t) + 1, float(a[0]), float(a[1]), float(b[0]), float(b[1]), float(e), float(g)]
         for p, t, a, b, e, g in zip(obs.pose, obs.target_idx0, obs.uv, uv_unit, err_px, ang)])
    mre = float(np.sqrt(np.sum(d * d) / d.size))          # Eq. 21, as the fit's MRE
    ang_rms = float(np.sqrt(np.mean(ang * ang)))
    ctx.record.summary.update(verify_mre_px=mre, verify_angular_rms_arcsec=ang_rms,
                              verify_n_points=n)
    ctx.measure("verify_mre_px", mre, ctx.cfg.limits.verify_mre_px,
                description="held-out poses, reprojection by the unit (world2cam)")
    ctx.measure("verify_angular_rms_arcsec", ang_rms, ctx.cfg.limits.verify_angular_rms_arcsec,
                description="held-out poses, rays by the unit (cam2world)")
