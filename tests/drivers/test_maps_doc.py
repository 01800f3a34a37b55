"""The register-map documents in station_config/maps/ and the constants the code uses agree."""
from __future__ import annotations

import os
import re

import pytest

from drivers.modbus_util import Rd60xxMap, TableMap

MAPS = os.path.join(os.path.dirname(__file__), "..", "..", "station_config", "maps")


def _rows(name):
    with open(os.path.join(MAPS, name), encoding="utf-8") as fh:
        for line in fh:
            m = re.match(r"\| (\d+)(?:-(\d+)|, (\d+))? \| (\d+)(?:-\d+)? \| ([A-Z_]+)(?:, ([A-Z_]+))? \|", line)
            if m:
                yield int(m.group(1)), int(m.group(4)), m.group(5), m.group(6)


@pytest.mark.parametrize("doc, cls", [("table_modbus.md", TableMap), ("rd60xx.md", Rd60xxMap)])
def test_documented_addresses_match_code(doc, cls):
    rows = list(_rows(doc))
    assert len(rows) >= 9
    for addr0, doc_number, name, second in rows:
        assert doc_number == 40001 + addr0, f"{doc}: {name}: 4xxxx number must be 40001 + addr0"
        assert getattr(cls, f"{name}_ADDR0") == addr0, f"{doc}: {name} documented at addr0 {addr0}"
        if second:
            assert getattr(cls, f"{second}_ADDR0") == addr0 + 1
