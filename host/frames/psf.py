"""The optics' point-spread function, integrated over each pixel's area.

``pixel_kernel(settings)`` returns E: the PSF convolved with the pixel's box, sampled on the
renderer's subsample lattice (step 1/oversample px, at half-integer subsample offsets), so that the
pixel-integrated image of a subsample at offset d from a pixel centre is ``E[d]`` (sums to 1 over
the pixel lattice). Default PSF: the polychromatic Airy pattern of a circular F/N aperture averaged
over the band (weighted by the spectrum of a ~350 C source), convolved with a small Gaussian for
aberrations/defocus. At F1.4, 8-14 um, 17 um pitch the Airy disc (first dark ring) is ~2.2 px across.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from scipy.special import j1

from host.frames.radiometry import spectral_radiance
from host.frames.settings import RenderSettings

_SPECTRUM_REF_C = 350.0


def psf_samples(settings: RenderSettings, radius_px: float):
    """PSF on the integer subsample grid (offsets j/ss px, |j| <= radius*ss), normalised to sum 1."""
    ss = settings.oversample
    J = int(np.ceil(radius_px * ss))
    d = np.arange(-J, J + 1) / ss
    X, Y = np.meshgrid(d, d)
    r_px = np.hypot(X, Y)
    if settings.psf_model == "gaussian":
        psf = np.exp(-0.5 * (r_px / settings.gaussian_sigma_px) ** 2)
    else:
        lam = np.linspace(settings.band_um[0], settings.band_um[1], 25) * 1e-6
        w = spectral_radiance(lam, _SPECTRUM_REF_C)
        w = w / w.sum()
        r_m = r_px * settings.pitch_um * 1e-6
        psf = np.zeros_like(r_px)
        for lam_i, w_i in zip(lam, w):
            x = np.pi * r_m / (lam_i * settings.f_number)
            with np.errstate(invalid="ignore", divide="ignore"):
                a = np.where(x > 0, 2.0 * j1(x) / np.where(x > 0, x, 1.0), 1.0)
            # unit-volume Airy pattern: peak pi / (4 (lambda N)^2)
            psf += w_i * a * a / (lam_i * settings.f_number) ** 2
        if settings.aberration_sigma_px > 0:
            s = settings.aberration_sigma_px * ss
            psf = cv2.GaussianBlur(psf, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_CONSTANT)
    psf[r_px > radius_px] = 0.0
    return psf / psf.sum()


@lru_cache(maxsize=32)
def pixel_kernel(settings: RenderSettings) -> np.ndarray:
    """E(m): table of the pixel-integrated PSF. Index m + M (M = table half-size) holds
    E((m + 0.5)/ss) for m in [-M, M-1], 2-D (rows = v offsets, cols = u offsets)."""
    ss = settings.oversample
    psf = psf_samples(settings, settings.psf_radius_px)
    J = (psf.shape[0] - 1) // 2
    # box of ss samples covering offsets j in [m - ss/2 + 1, m + ss/2]: m ranges over [-M, M-1]
    M = J + ss // 2
    pad = np.zeros((2 * M + ss, 2 * M + ss))
    o = M - J + ss // 2 - 1  # place psf[j = -J] at index (m = -M) + ss/2 - 1 + ... (see below)
    pad[o:o + psf.shape[0], o:o + psf.shape[1]] = psf
    # E[m] = sum_{k=0}^{ss-1} psf[m - ss/2 + 1 + k]; with padded index p = j + J + o
    c = np.cumsum(np.cumsum(pad, 0), 1)
    c = np.pad(c, ((1, 0), (1, 0)))
    idx = np.arange(2 * M)  # m + M
    lo = idx                # padded index of j = m - ss/2 + 1  ->  m + M - ss/2 + 1 - ... = idx
    hi = idx + ss
    E = c[hi][:, hi] - c[lo][:, hi] - c[hi][:, lo] + c[lo][:, lo]
    E.setflags(write=False)
    return E
