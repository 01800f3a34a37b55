"""Assigning spots to targets.

* :func:`match_by_prediction`: the station's matching. Given a predicted pixel per target (from a
  rough model), solve the assignment with the Hungarian method
  (``scipy.optimize.linear_sum_assignment``) on Euclidean distances gated at ``gate_px``; an
  assignment is ambiguous when another spot (or another target) is within ``ambiguity_px`` of the
  chosen distance, and ambiguous frames are rejected rather than guessed.
* :func:`match_by_radial_order`: the paper's step 4: sort spots by radial distance from the image
  centre and give them the targets in their known radial order (innermost first).
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

_BIG = 1e9


def predicted_array(predicted, n_targets: int | None = None) -> np.ndarray:
    """Normalise ``predicted`` ({target 1-based: (u, v)} or an (K, 2) array with NaN rows for
    targets not expected on the frame) to a (K, 2) float array."""
    if isinstance(predicted, dict):
        K = n_targets or (max(predicted) if predicted else 0)
        out = np.full((K, 2), np.nan)
        for t, uv in predicted.items():
            if not (1 <= int(t) <= K):
                raise ValueError(f"predicted target {t!r} is not in 1..{K}")
            out[int(t) - 1] = uv
        return out
    arr = np.asarray(predicted, float)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"predicted must be (K, 2), got shape {arr.shape}")
    return arr


def match_by_prediction(spots_uv, predicted, gate_px: float = 12.0, ambiguity_px: float = 3.0):
    """Assign spots to targets. Returns (target_of_spot: list[int|None] (1-based), status:
    list[str|None] per spot ("unmatched" / "ambiguous" / None when matched), ambiguous: bool).

    A spot farther than ``gate_px`` from every predicted target is "unmatched". A matched pair
    (t, s) is ambiguous when some other candidate spot is within ``ambiguity_px`` of d(t, s)
    from target t, or some other predicted target is within ``ambiguity_px`` of d(t, s) from s.
    """
    S = np.asarray(spots_uv, float).reshape(-1, 2)
    P = predicted_array(predicted)
    n = len(S)
    tgt = [None] * n
    status = ["unmatched"] * n
    ok_t = np.isfinite(P).all(1)
    if n == 0 or not ok_t.any():
        return tgt, status, False
    t_idx = np.nonzero(ok_t)[0]
    D = np.linalg.norm(S[:, None, :] - P[None, t_idx, :], axis=-1)      # (n, Kv)
    C = np.where(D <= gate_px, D, _BIG)
    rows, cols = linear_sum_assignment(C)
    ambiguous = False
    for r, c in zip(rows, cols):
        if C[r, c] >= _BIG:
            continue
        d = D[r, c]
        other_spots = np.delete(D[:, c], r)
        other_tgts = np.delete(D[r, :], c)
        amb = (np.any(other_spots <= min(d + ambiguity_px, gate_px))
               or np.any(other_tgts <= min(d + ambiguity_px, gate_px)))
        if amb:
            status[r] = "ambiguous"
            ambiguous = True
        else:
            tgt[r] = int(t_idx[c]) + 1
            status[r] = None
    if ambiguous:   # gated competitors of an ambiguous pair are ambiguous too
        for r in range(n):
            if status[r] == "unmatched" and np.any(D[r] <= gate_px):
                status[r] = "ambiguous"
    return tgt, status, ambiguous


def match_by_radial_order(spots_uv, radial_order, centre_uv=(191.5, 143.5)):
    """The paper's step 4. ``radial_order``: target numbers (1-based), innermost first. The spots
    get those targets in order of increasing distance from ``centre_uv`` when their number equals
    ``len(radial_order)``; otherwise nothing can be assigned (returns all None, False)."""
    S = np.asarray(spots_uv, float).reshape(-1, 2)
    order = list(radial_order or ())
    if len(S) == 0 or len(S) != len(order):
        return [None] * len(S), False
    r = np.hypot(S[:, 0] - centre_uv[0], S[:, 1] - centre_uv[1])
    tgt = [None] * len(S)
    for rank, i in enumerate(np.argsort(r, kind="stable")):
        tgt[int(i)] = int(order[rank])
    return tgt, True


def radial_order_from_prediction(predicted, centre_uv=(191.5, 143.5)):
    """Targets expected on the frame, innermost first (what the paper's operator knows from the
    layout of the targets)."""
    P = predicted_array(predicted)
    ok = np.isfinite(P).all(1)
    idx = np.nonzero(ok)[0]
    r = np.hypot(P[idx, 0] - centre_uv[0], P[idx, 1] - centre_uv[1])
    return tuple(int(i) + 1 for i in idx[np.argsort(r, kind="stable")])
