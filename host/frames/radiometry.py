"""Band radiance of a grey body in the camera's 8-14 um band (Planck's law integrated numerically).

Pure functions. Radiance unit: W m^-2 sr^-1 (band-integrated). Temperatures in degrees Celsius at the
API. A table of L(T) on a fine temperature grid is built once and interpolated, so converting a whole
frame of temperatures costs one ``np.interp``.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

H_J_S = 6.62607015e-34
C_M_S = 2.99792458e8
KB_J_K = 1.380649e-23
ZERO_C_K = 273.15


def spectral_radiance(wavelength_m, temp_c):
    """Planck spectral radiance B(lambda, T) in W m^-2 sr^-1 m^-1 (broadcasts)."""
    lam = np.asarray(wavelength_m, float)
    T = np.asarray(temp_c, float) + ZERO_C_K
    return 2.0 * H_J_S * C_M_S**2 / lam**5 / np.expm1(H_J_S * C_M_S / (lam * KB_J_K * T))


@lru_cache(maxsize=16)
def _band_table(band_um: tuple[float, float]):
    lam = np.linspace(band_um[0] * 1e-6, band_um[1] * 1e-6, 301)
    t = np.linspace(-100.0, 1200.0, 2601)                      # 0.5 C steps
    L = np.trapezoid(spectral_radiance(lam[None, :], t[:, None]), lam, axis=1)
    return t, L


def band_radiance(temp_c, band_um: tuple[float, float] = (8.0, 14.0)):
    """Band-integrated radiance of a black body at ``temp_c`` (scalar or array), W m^-2 sr^-1.
    Valid from -100 to 1200 C (raises outside: a target that hot is a configuration error)."""
    t_tab, L_tab = _band_table(tuple(float(b) for b in band_um))
    T = np.asarray(temp_c, float)
    if np.any(T < t_tab[0]) or np.any(T > t_tab[-1]):
        raise ValueError(f"temperature outside [{t_tab[0]}, {t_tab[-1]}] C: {T}")
    return np.interp(T, t_tab, L_tab)


def band_radiance_slope(temp_c, band_um: tuple[float, float] = (8.0, 14.0)):
    """dL/dT in W m^-2 sr^-1 K^-1 (central difference over 0.5 K)."""
    return (band_radiance(np.asarray(temp_c) + 0.25, band_um)
            - band_radiance(np.asarray(temp_c) - 0.25, band_um)) / 0.5
