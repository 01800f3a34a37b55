"""A stored batch (pass, verification FAIL, thermal FAIL) written by the station's engine and store."""
import pytest

from tests.reports.fakerun import write_batch

UNITS = [("SN1001", None), ("SN1002", "verify_offset"), ("SN1003", "thermal")]


@pytest.fixture(scope="session")
def stored(tmp_path_factory):
    """{"db", "runs_dir", "batch_id", "run_ids"}: the station objects are gone when this returns."""
    return write_batch(tmp_path_factory.mktemp("station"), UNITS)
