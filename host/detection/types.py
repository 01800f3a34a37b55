"""Result types of control-point detection (JSON-ready)."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

REJECTION_REASONS = (
    "truncated_border",     # the spot's window runs off the sensor (or off the read-out window)
    "truncated_blind",      # the blind centre's edge cuts the spot (its background is not flat)
    "truncated_lens",       # the lens image's outer edge cuts the spot
    "background_not_flat",  # the background ring is not flat for another reason
    "saturated",            # a pixel of the spot is at the ADC's full scale
    "merged",               # two spots touch or overlap: neither centre can be trusted
    "hot_pixel",            # a single-pixel spike, not an optical spot
    "extended",             # a bright structure larger than a spot window (an edge sliver)
    "too_faint",            # below the signal floor
    "size",                 # paper method: component size outside the target range
    "grey_level",           # paper method: not among the brightest components
    "unmatched",            # no predicted target near it (a glint, a reflection)
    "ambiguous",            # more than one target/spot fits: the frame's assignment is not unique
)
FRAME_FLAGS = ("no_targets", "ambiguous", "radial_count_mismatch")


@dataclass
class Spot:
    """A located control point. (u, v) in full-frame pixels (u = column, (0,0) = centre of the
    top-left pixel); ``sum`` and ``peak`` in counts above the local background (paper method:
    thresholded grey values, Eq. 1); ``area`` in pixels; ``target`` 1-based or None."""

    u: float
    v: float
    sum: float
    peak: float
    area: int
    target: int | None = None
    flags: list = field(default_factory=list)

    def as_dict(self):
        return asdict(self)


@dataclass
class Rejection:
    u: float
    v: float
    reason: str

    def __post_init__(self):
        if self.reason not in REJECTION_REASONS:
            raise ValueError(f"unknown rejection reason {self.reason!r}")

    def as_dict(self):
        return asdict(self)


@dataclass
class DetectionResult:
    """All spots found in one frame (matched or not) and every candidate rejected, with why."""

    spots: list = field(default_factory=list)
    rejected: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    method: str = "default"

    def matched(self) -> dict:
        """{target (1-based): Spot} of the matched spots."""
        return {s.target: s for s in self.spots if s.target is not None}

    def as_dict(self, frame: str | None = None) -> dict:
        d = {"spots": [s.as_dict() for s in self.spots],
             "rejected": [r.as_dict() for r in self.rejected],
             "flags": list(self.flags), "method": self.method}
        return {"frame": frame, **d} if frame is not None else d
