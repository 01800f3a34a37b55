"""Frame simulator: physically honest infrared frames of the heater targets (pure, seeded).

Public API: :func:`render_frame`, :class:`RenderSettings`, :class:`RenderedFrame`,
:class:`TargetTruth`, :func:`spot_patches`, :func:`noise_sigma_counts`; PNG/NPY I/O in
:mod:`host.frames.io`.
"""
from host.frames.render import (STATES, RenderedFrame, SpotPatch, TargetTruth, defect_pixels,
                                noise_sigma_counts, render_frame, spot_patches)
from host.frames.settings import RenderSettings

DEFAULT_TEMPS_C = (400.0, 350.0, 300.0)
"""Default heater temperatures of D1..D3 (within the paper's 200-500 C)."""

__all__ = ["STATES", "RenderedFrame", "SpotPatch", "TargetTruth", "RenderSettings", "render_frame",
           "spot_patches", "noise_sigma_counts", "defect_pixels", "DEFAULT_TEMPS_C"]
