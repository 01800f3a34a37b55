"""The pose plan (pure): which table poses, in which order, which are held out for verification,
and which are worth a frame read-out given a rough camera model.

Pose index = the 0-based index in raster order (X outer, Z inner): ``pose = ix * nz + iz``, the
``pose`` column of observation files (docs/CONVENTIONS.md). The execution order may differ
(serpentine: Z reverses on every other X row, so the inner axis never unwinds a full turn).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.calibration.geometry import field_angle_deg
from host.calibration.simulation import Extrinsics

FIELD_MIN_DEG = 30.0        # the blind centre
FIELD_MAX_DEG = 90.0


@dataclass(frozen=True)
class Pose:
    index: int                   # 0-based plan index (raster order)
    omega_x_deg: float
    omega_z_deg: float
    holdout: bool                # held out of the fit, used for verification


def build_plan(plan_cfg) -> list[Pose]:
    """All poses of the plan in EXECUTION order."""
    xs, zs = plan_cfg.omega_x.values(), plan_cfg.omega_z.values()
    nz = len(zs)
    k = plan_cfg.holdout_every
    out = []
    for ix, x in enumerate(xs):
        izs = range(nz)
        if plan_cfg.order == "serpentine" and ix % 2 == 1:
            izs = reversed(range(nz))
        for iz in izs:
            idx = ix * nz + iz
            out.append(Pose(idx, float(x), float(zs[iz]), holdout=(idx % k == k // 2)))
    if plan_cfg.max_poses is not None:
        out = out[: plan_cfg.max_poses]
    return out


@dataclass(frozen=True)
class RoughModel:
    """A camera + extrinsics good enough to predict where spots land (not the calibration)."""

    camera: object               # a host.calibration.models model (project(X_cam) -> uv, valid)
    extrinsics: Extrinsics       # mount, targets, offset form and table axis order
    source: str = "guess"        # "guess" | "fit@<n points>"

    def predict(self, omega_x_deg: float, omega_z_deg: float):
        """(K, 2) predicted pixels and (K,) field angles (deg) of each target at one pose."""
        X = self.extrinsics.points_in_camera(np.array([float(omega_x_deg)]),
                                             np.array([float(omega_z_deg)]))[0]
        uv, _ = self.camera.project(X)
        return uv, field_angle_deg(X)


def visible(uv, theta_deg, width: int, height: int, *, margin_deg: float = 0.0,
            margin_px: float = 0.0):
    """(K,) bool: predicted on the sensor and in the lens's annulus, widened by the margins
    (a positive margin accepts near-misses: use it to decide whether a pose is worth reading)."""
    uv = np.asarray(uv, float)
    ok = np.isfinite(uv).all(-1)
    th = np.asarray(theta_deg, float)
    with np.errstate(invalid="ignore"):
        ok &= (th >= FIELD_MIN_DEG - margin_deg) & (th < FIELD_MAX_DEG + margin_deg)
        ok &= (uv[:, 0] >= -0.5 - margin_px) & (uv[:, 0] <= width - 0.5 + margin_px)
        ok &= (uv[:, 1] >= -0.5 - margin_px) & (uv[:, 1] <= height - 0.5 + margin_px)
    return ok


def window_around(u: float, v: float, size: int, width: int, height: int):
    """(col0, row0, w, h) of a size x size window centred on (u, v), clipped to the sensor."""
    half = size // 2
    c0 = int(round(u)) - half
    r0 = int(round(v)) - half
    c0 = min(max(c0, 0), width - size)
    r0 = min(max(r0, 0), height - size)
    return c0, r0, size, size


def survey_poses(plan: list[Pose], model: RoughModel, n: int, width: int, height: int) -> list[Pose]:
    """Up to ``n`` fit poses where the rough model sees every target comfortably, spread over the
    plan (farthest-point sampling in (omega_x, omega_z) with Z wrap-around): their full frames
    seed the first fitted rough model."""
    cand = []
    for p in plan:
        if p.holdout:
            continue
        uv, th = model.predict(p.omega_x_deg, p.omega_z_deg)
        if visible(uv, th, width, height, margin_deg=-5.0, margin_px=-20.0).all():
            cand.append(p)
    if not cand:
        return []
    pts = np.array([[p.omega_x_deg, p.omega_z_deg] for p in cand])

    def dist(a, b):
        dz = np.abs(a[..., 1] - b[..., 1]) % 360.0
        dz = np.minimum(dz, 360.0 - dz)
        return np.hypot(a[..., 0] - b[..., 0], dz)

    chosen = [int(np.argmax(pts[:, 0]))]
    d = dist(pts, pts[chosen[0]])
    while len(chosen) < min(n, len(cand)):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, dist(pts, pts[i]))
    return [cand[i] for i in chosen]
