"""Fixtures shared with tests/frames: ``cam`` and ``ext``, the Table 2 truth (loaded by path, so
the suite runs from any working directory)."""
import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "_frames_conftest", Path(__file__).resolve().parents[1] / "frames" / "conftest.py")
_frames = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_frames)
cam, ext = _frames.cam, _frames.ext
