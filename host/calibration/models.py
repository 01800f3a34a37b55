"""Camera models: the paper's ideal equidistant model (Eqs. 7-10) and Scaramuzza's polynomial model
(Eq. 11) with the paper's affine (Eq. 12).

Pixel convention: u = column, v = row, (0, 0) is the centre of the top-left pixel; camera frame
X along +u, Y along +v, Z the optical axis (looking along +Z, field angle measured from +Z).

Contract of every model (kalibr/GIANT style, one shared test harness checks them all):
    param_names: tuple[str, ...]  and  params: np.ndarray (same order)
    project(X_cam (N,3)) -> (uv (N,2), valid (N,) bool)       # invalid rows are NaN
    unproject(uv (N,2)) -> unit vectors (N,3)
    with_params(vector) -> a new model of the same kind
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

SENSOR_WIDTH = 384
SENSOR_HEIGHT = 288
PITCH_UM = 17.0
FOCAL_MM = 2.3


@dataclass(frozen=True)
class EquidistantModel:
    """Ideal model: rho = f * theta, u = u0 + rho cos(phi), v = v0 + rho sin(phi) (Eqs. 7-10).
    ``f_px`` is the focal length in pixels (f_mm * 1000 / pitch_um)."""

    u0: float
    v0: float
    f_px: float
    width: int = SENSOR_WIDTH
    height: int = SENSOR_HEIGHT

    param_names = ("u0", "v0", "f_px")

    @classmethod
    def from_mm(cls, u0, v0, f_mm=FOCAL_MM, pitch_um=PITCH_UM, **kw):
        return cls(u0, v0, f_mm * 1000.0 / pitch_um, **kw)

    @property
    def params(self):
        return np.array([self.u0, self.v0, self.f_px])

    def with_params(self, p):
        return replace(self, u0=float(p[0]), v0=float(p[1]), f_px=float(p[2]))

    def project(self, X_cam):
        X = np.atleast_2d(np.asarray(X_cam, float))
        r = np.hypot(X[:, 0], X[:, 1])
        theta = np.arctan2(r, X[:, 2])
        rho = self.f_px * theta
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = np.where(r > 0, rho / np.where(r > 0, r, 1.0), 0.0)
        uv = np.stack([self.u0 + scale * X[:, 0], self.v0 + scale * X[:, 1]], -1)
        valid = np.isfinite(uv).all(-1) & (np.linalg.norm(X, axis=-1) > 0)
        uv[~valid] = np.nan
        return uv, valid

    def unproject(self, uv):
        uv = np.atleast_2d(np.asarray(uv, float))
        du, dv = uv[:, 0] - self.u0, uv[:, 1] - self.v0
        rho = np.hypot(du, dv)
        theta = rho / self.f_px
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.where(rho > 0, du / np.where(rho > 0, rho, 1.0), 1.0)
            s = np.where(rho > 0, dv / np.where(rho > 0, rho, 1.0), 0.0)
        return np.stack([c * np.sin(theta), s * np.sin(theta), np.cos(theta)], -1)


@dataclass(frozen=True)
class ScaramuzzaModel:
    """Polynomial model of Eq. 11 with the affine of Eq. 12.

    ray ~ [u', v', P(rho)], P(rho) = a0 + a2 rho^2 + ... + aN rho^N (a1 = 0), rho = |(u', v')|;
    [u, v] = [[k, s], [0, 1]] [u', v'] + [u0, v0].
    ``a`` holds (a0, a2, a3, ..., aN): the coefficients with a1 omitted, ascending powers.
    """

    u0: float
    v0: float
    k: float
    s: float
    a: tuple = (136.9, -0.0027, 2.43e-6, -1.98e-8)
    width: int = SENSOR_WIDTH
    height: int = SENSOR_HEIGHT
    _lut: tuple = field(default=None, repr=False, compare=False)

    @property
    def order(self) -> int:
        return len(self.a)  # N: (a0, a2..aN) has N entries

    @property
    def param_names(self):
        return ("u0", "v0", "k", "s", "a0") + tuple(f"a{i}" for i in range(2, self.order + 1))

    @property
    def params(self):
        return np.array([self.u0, self.v0, self.k, self.s, *self.a], float)

    def with_params(self, p):
        p = [float(x) for x in p]
        return ScaramuzzaModel(p[0], p[1], p[2], p[3], tuple(p[4:]), self.width, self.height)

    def poly_full(self):
        """Ascending coefficients of P including the zero a1: [a0, 0, a2, ..., aN]."""
        return np.array([self.a[0], 0.0, *self.a[1:]], float)

    def P(self, rho):
        return np.polynomial.polynomial.polyval(rho, self.poly_full())

    def dP(self, rho):
        return np.polynomial.polynomial.polyval(rho, np.polynomial.polynomial.polyder(self.poly_full()))

    # -- image <-> image-plane (affine of Eq. 12)
    def to_pixels(self, up, vp):
        return self.k * up + self.s * vp + self.u0, vp + self.v0

    def from_pixels(self, u, v):
        vp = v - self.v0
        return (u - self.u0 - self.s * vp) / self.k, vp

    def unproject(self, uv):
        uv = np.atleast_2d(np.asarray(uv, float))
        up, vp = self.from_pixels(uv[:, 0], uv[:, 1])
        ray = np.stack([up, vp, self.P(np.hypot(up, vp))], -1)
        return ray / np.linalg.norm(ray, axis=-1, keepdims=True)

    def _theta_lut(self):
        """theta(rho) = atan2(rho, P(rho)) on the first monotone branch from rho = 0: the table
        that picks the smallest positive root of rho cos(theta) - P(rho) sin(theta) = 0."""
        lut = object.__getattribute__(self, "_lut")
        if lut is None:
            rho_max = 4.0 * float(np.hypot(self.width, self.height))
            rho = np.linspace(0.0, rho_max, 8193)
            th = np.arctan2(rho, self.P(rho))
            inc = np.diff(th) > 0
            stop = int(np.argmin(inc)) if not inc.all() else len(inc)
            lut = (rho[: stop + 1], th[: stop + 1])
            object.__setattr__(self, "_lut", lut)
        return lut

    def rho_of_theta(self, theta):
        """Smallest positive rho whose ray has field angle ``theta`` (radians); NaN where none."""
        theta = np.asarray(theta, float)
        rho_t, th_t = self._theta_lut()
        ok = (theta >= 0) & (theta <= th_t[-1])
        rho = np.interp(theta, th_t, rho_t)
        c, s = np.cos(theta), np.sin(theta)
        for _ in range(4):  # Newton on F(rho) = rho cos(theta) - P(rho) sin(theta)
            F = rho * c - self.P(rho) * s
            dF = c - self.dP(rho) * s
            with np.errstate(invalid="ignore", divide="ignore"):
                step = np.where(np.abs(dF) > 1e-300, F / dF, 0.0)
            rho = rho - step
        rho = np.where(ok, rho, np.nan)
        return rho

    def project(self, X_cam):
        X = np.atleast_2d(np.asarray(X_cam, float))
        r = np.hypot(X[:, 0], X[:, 1])
        theta = np.arctan2(r, X[:, 2])
        rho = self.rho_of_theta(theta)
        with np.errstate(invalid="ignore", divide="ignore"):
            cphi = np.where(r > 0, X[:, 0] / np.where(r > 0, r, 1.0), 1.0)
            sphi = np.where(r > 0, X[:, 1] / np.where(r > 0, r, 1.0), 0.0)
        u, v = self.to_pixels(rho * cphi, rho * sphi)
        uv = np.stack([u, v], -1)
        valid = np.isfinite(uv).all(-1) & (np.linalg.norm(X, axis=-1) > 0)
        uv[~valid] = np.nan
        return uv, valid


# The paper's Table 2 simulation truth (intrinsics)
TABLE2_TRUE_INTRINSICS = ScaramuzzaModel(u0=195.0, v0=150.0, k=1.005, s=0.005,
                                         a=(136.9, -0.0027, 2.43e-6, -1.98e-8))
