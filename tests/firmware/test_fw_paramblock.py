"""Parameter block v1: host/paramblock.py and the firmware's C code agree byte for byte on the
golden vectors, and refuse the same blocks for the same reasons."""
from __future__ import annotations

import hashlib
import hmac
import math
import zlib

import numpy as np
import pytest

from drivers.sim import fwlib
from host import paramblock as pb
from host.calibration.models import TABLE2_TRUE_INTRINSICS, ScaramuzzaModel
from host.errors import InputError


def case_model(c) -> tuple[ScaramuzzaModel, pb.CalibrationMeta]:
    f = c.fields
    u0, v0, k, s = (float(x) for x in f[:4])
    w, h, n = int(f[4]), int(f[5]), int(f[6])
    a = tuple(float(x) for x in f[7:7 + n])
    t, station, run, mre, sw = c.meta
    return ScaramuzzaModel(u0, v0, k, s, a, w, h), pb.CalibrationMeta(int(t), station, run, float(mre), sw)


def test_golden_blocks_encode_to_the_file_bytes(golden):
    assert len(golden) >= 3
    for c in golden:
        model, meta = case_model(c)
        assert pb.encode(c.serial, model, meta) == c.block, c.name
        assert len(c.block) == pb.block_length(model.order)


def test_golden_blocks_decode_to_their_fields(golden, lib):
    for c in golden:
        model, meta = case_model(c)
        b = pb.decode(c.block)
        assert b.serial == c.serial and b.meta == meta
        assert b.model.params.tolist() == model.params.tolist()
        assert (b.model.width, b.model.height) == (384, 288)
        assert b.crc32 == zlib.crc32(c.block[:-4])
        assert fwlib.block_reason(c.block, c.serial) == 0, c.name


def test_refused_blocks_same_reason_in_python_and_c(golden, lib):
    c = golden[0]
    assert len(c.bad) >= 20
    for code, what, data in c.bad:
        with pytest.raises(pb.ParamBlockError) as ei:
            pb.check(pb.decode(data), c.serial, 384, 288)
        assert ei.value.reason_code == code, what
        assert fwlib.block_reason(data, c.serial) == code, what


def test_random_models_same_bytes_and_verdict_in_c(lib):
    rng = np.random.default_rng(7)
    base = TABLE2_TRUE_INTRINSICS
    for i in range(200):
        p = base.params.copy()
        p[:4] += rng.normal(0, [2.0, 2.0, 0.003, 0.003])
        p[4:] *= 1 + rng.normal(0, 0.01, len(p) - 4)
        model = base.with_params(p)
        meta = pb.CalibrationMeta(int(rng.integers(0, 2**40)), f"ST-{i}", f"run-{i:05d}", float(rng.uniform(0, 1)),
                                  "irhs-0.1.0")
        data = pb.encode("IRHS-0042", model, meta)
        assert fwlib.block_reason(data, "IRHS-0042") == 0
        assert fwlib.block_reason(data, "IRHS-0043") == pb.REASONS["wrong_serial"]
        assert pb.decode(data).model.params.tolist() == model.params.tolist()


def test_encode_refuses_what_the_unit_would_refuse():
    m = TABLE2_TRUE_INTRINSICS
    meta = pb.CalibrationMeta(0, "ST-01", "r1", 0.1, "v")
    with pytest.raises(pb.ParamBlockError) as ei:
        pb.encode("IRHS-0001", m.with_params([*m.params[:2], 3.0, *m.params[3:]]), meta)
    assert ei.value.reason == "range" and ei.value.field == "k" and "'k'" in str(ei.value)
    assert isinstance(ei.value, InputError) and ei.value.exit_code == 2
    with pytest.raises(pb.ParamBlockError) as ei:
        pb.encode("IRHS-0001", m, pb.CalibrationMeta(0, "x" * 17, "r", 0.1, "v"))
    assert ei.value.field == "station_id"
    with pytest.raises(pb.ParamBlockError):
        pb.encode("IRHS-0001", m, pb.CalibrationMeta(0, "STé", "r", 0.1, "v"))
    with pytest.raises(pb.ParamBlockError) as ei:
        pb.encode("IRHS-0001", m, pb.CalibrationMeta(0, "ST", "r", math.nan, "v"))
    assert ei.value.field == "mre_px"
    with pytest.raises(pb.ParamBlockError) as ei:
        pb.decode(b"IRHP")
    assert ei.value.reason == "bad_length"


def test_firmware_crc_and_hmac_match_zlib_and_hashlib(lib):
    rng = np.random.default_rng(3)
    for n in (0, 1, 55, 56, 63, 64, 65, 1000):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        key = rng.integers(0, 256, int(rng.integers(0, 140)), dtype=np.uint8).tobytes()
        assert fwlib.crc32(data) == zlib.crc32(data)
        assert fwlib.hmac_sha256(key, data) == hmac.new(key, data, hashlib.sha256).digest()


def test_golden_points_still_match_the_python_model(golden):
    """The Python model of today reproduces the committed vectors (so the C tests check against it)."""
    for c in golden:
        model, _ = case_model(c)
        c2w = np.array(c.c2w)
        rays = model.unproject(c2w[:, :2])
        assert (np.linalg.norm(rays - c2w[:, 2:5], axis=1) * c2w[:, 5]).max() < 1e-10, c.name
        w2c = np.array([p for p in c.w2c if not math.isnan(p[3])])
        uv, ok = model.project(w2c[:, :3])
        assert ok.all() and np.abs(uv - w2c[:, 3:5]).max() < 1e-10, c.name
        none = np.array([p for p in c.w2c if math.isnan(p[3])])
        assert np.isnan(model.project(none[:, :3])[0]).all(), c.name
