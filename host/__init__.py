"""irhs-station host side: calibration math, detection, frame simulation, station engine, CLI."""
from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("irhs-station")
except _metadata.PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+src"
