"""Fixtures of the calibration suite."""
import pytest

from calib_reference import OCAM_FILES


@pytest.fixture(params=OCAM_FILES, ids=[f.name.split("_")[0] for f in OCAM_FILES])
def ocam_file(request):
    return request.param
