"""``detect``: spots of one frame (or read-out window), matched to targets.

Methods:
* ``"paper"``: Section 2.5 as printed: Eq. 1 threshold, OpenCV connected components, size and
  grey-level identification, Eq. 2 weighted centroid, step 4 radial-distance matching.
* ``"default"``: the station's detector (:func:`host.detection.locate.locate_default`), matched by
  prediction (Hungarian, ambiguity rejection), falling back to the radial order.
See docs/DETECTION.md for the measurements behind the choice.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from host.detection.config import DetectionConfig
from host.detection.locate import locate_default, locate_paper
from host.detection.matching import (match_by_prediction, match_by_radial_order, predicted_array,
                                     radial_order_from_prediction)
from host.detection.types import DetectionResult, Rejection

METHODS = ("paper", "default")


def _match(result: DetectionResult, predicted, radial_order, config: DetectionConfig, use_hungarian):
    uv = [(s.u, s.v) for s in result.spots]
    centre = config.geometry.centre_uv
    if predicted is not None and use_hungarian:
        tgt, status, amb = match_by_prediction(uv, predicted, config.gate_px, config.ambiguity_px)
        if amb:
            result.flags.append("ambiguous")
            if config.reject_ambiguous_frames:
                status = ["ambiguous" if st is None or st == "ambiguous" else st for st in status]
                tgt = [None] * len(tgt)
        keep = []
        for sp, t, st in zip(result.spots, tgt, status):
            if st is None:
                sp.target = t
                keep.append(sp)
            else:
                result.rejected.append(Rejection(sp.u, sp.v, st))
        result.spots = keep
        return
    order = radial_order
    if order is None and predicted is not None:
        order = radial_order_from_prediction(predicted, centre)
    if order is None:
        return
    tgt, ok = match_by_radial_order(uv, order, centre)
    if not ok and result.spots:
        result.flags.append("radial_count_mismatch")
    for sp, t in zip(result.spots, tgt):
        sp.target = t


def detect(frame, method: str = "default", predicted=None, config: DetectionConfig = DetectionConfig(),
           origin=(0, 0), radial_order: Sequence[int] | None = None) -> DetectionResult:
    """Locate and match the control points of one frame.

    frame: 2-D array of raw counts: the full frame, or a read-out window whose top-left pixel is
    sensor pixel ``origin`` = (col0, row0) (results are in full-frame pixels either way).
    predicted: optional predicted pixel per target ({target: (u, v)} or (K, 2) with NaN rows for
    targets not expected), e.g. from a rough model; the default method then matches by the
    Hungarian method, the paper's method uses it only for the radial order and the spot count.
    radial_order: target numbers innermost first (the paper's step 4) when there is no prediction.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    arr = np.asarray(frame)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"frame must be a non-empty 2-D array, got shape {arr.shape}")
    if method == "paper":
        expected = None
        if predicted is not None:
            P = predicted_array(predicted)
            expected = int(np.isfinite(P).all(1).sum())
        elif radial_order is not None:
            expected = len(radial_order)
        spots, rejected = locate_paper(arr, config, origin, expected)
    else:
        spots, rejected = locate_default(arr, config, origin)
    result = DetectionResult(spots, rejected, [], method)
    _match(result, predicted, radial_order, config, use_hungarian=(method == "default"))
    if not result.spots:
        result.flags.append("no_targets")
    return result


def detect_windows(window_pixels: Sequence, windows: Sequence, method: str = "default",
                   predicted=None, config: DetectionConfig = DetectionConfig(),
                   radial_order=None) -> DetectionResult:
    """Detect over a set of read-out windows (objects with col0, row0: e.g.
    ``drivers.interfaces.Window``) as one frame: spots from all windows (a spot seen in two
    overlapping windows kept once), then one matching. The noise level, if not configured, is
    estimated from all windows together."""
    if len(window_pixels) != len(windows):
        raise ValueError("window_pixels and windows must pair up")
    if config.noise_sigma_counts is None and window_pixels:
        from host.detection.locate import estimate_noise_counts

        sig = np.median([estimate_noise_counts(w) for w in window_pixels])
        config = config.replace(noise_sigma_counts=float(sig))
    spots, rejected = [], []
    for px, win in zip(window_pixels, windows):
        r = detect(px, method, None, config, (int(win.col0), int(win.row0)))
        for sp in r.spots:
            if all(abs(sp.u - o.u) > 0.5 or abs(sp.v - o.v) > 0.5 for o in spots):
                spots.append(sp)
        rejected.extend(r.rejected)
    result = DetectionResult(spots, rejected, [], method)
    _match(result, predicted, radial_order, config, use_hungarian=(method == "default"))
    if not result.spots:
        result.flags.append("no_targets")
    return result
