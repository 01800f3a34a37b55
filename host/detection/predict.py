"""Where each target should appear, from a (rough) model: the input of matching by prediction."""
from __future__ import annotations

import numpy as np

from host.calibration.geometry import field_angle_deg


def predict_targets(model, extrinsics, omega_x_deg: float, omega_z_deg: float,
                    blind_field_deg: float = 30.0, lens_field_max_deg: float = 90.0,
                    margin_px: float = 2.0) -> np.ndarray:
    """(K, 2) predicted pixels of the targets at one table pose, NaN rows for targets not expected
    on the frame (field angle outside [blind, lens max) or farther than ``margin_px`` off the
    sensor). ``model``: a camera model with ``project``; ``extrinsics``:
    :class:`host.calibration.simulation.Extrinsics` (mount and target positions)."""
    X = extrinsics.points_in_camera(np.array([float(omega_x_deg)]), np.array([float(omega_z_deg)]))[0]
    uv, ok = model.project(X)
    th = field_angle_deg(X)
    with np.errstate(invalid="ignore"):
        vis = (ok & (th >= blind_field_deg) & (th < lens_field_max_deg)
               & (uv[:, 0] >= -margin_px) & (uv[:, 0] <= model.width - 1 + margin_px)
               & (uv[:, 1] >= -margin_px) & (uv[:, 1] <= model.height - 1 + margin_px))
    uv = np.array(uv, float)
    uv[~vis] = np.nan
    return uv
