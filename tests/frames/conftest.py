"""Fixtures of the frame-simulator tests: the Table 2 truth camera and geometry."""
import pytest

from host.calibration.models import TABLE2_TRUE_INTRINSICS
from host.calibration.simulation import TABLE2_TRUE_EXTRINSICS


@pytest.fixture
def cam():
    return TABLE2_TRUE_INTRINSICS


@pytest.fixture
def ext():
    return TABLE2_TRUE_EXTRINSICS
