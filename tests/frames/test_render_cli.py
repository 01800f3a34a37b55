"""`irhs render`: writes a viewable 16-bit PNG (or .npy) and the truth; bad input exits 2."""
import json

import numpy as np
import pytest

from host.calibration.obsio import _extrinsics_dict
from host.cli import main
from host.frames.io import read_frame


@pytest.fixture
def result_json(tmp_path, cam, ext):
    doc = {"intrinsics": {"u0": cam.u0, "v0": cam.v0, "k": cam.k, "s": cam.s, "a0": cam.a[0],
                          "a2": cam.a[1], "a3": cam.a[2], "a4": cam.a[3], "width": 384,
                          "height": 288},
           "extrinsics": _extrinsics_dict(ext)}
    p = tmp_path / "RESULT.json"
    p.write_text(json.dumps(doc))
    return p


def test_render_png_and_truth(tmp_path, result_json, cam, ext):
    out, truth = tmp_path / "f.png", tmp_path / "t.json"
    rc = main(["render", "--model", str(result_json), "--pose", "45", "30", "--out", str(out),
               "--truth", str(truth), "--seed", "3", "--preview", str(tmp_path / "p.png")])
    assert rc == 0
    import cv2

    prev = cv2.imread(str(tmp_path / "p.png"), cv2.IMREAD_UNCHANGED)
    assert prev.dtype == np.uint8 and prev.shape == (288, 384) and prev.max() == 255
    px = read_frame(out)
    assert px.dtype == np.uint16 and px.shape == (288, 384) and px.max() > 4000
    doc = json.loads(truth.read_text())
    X = ext.points_in_camera(np.array([45.0]), np.array([30.0]))[0]
    uv, _ = cam.project(X)
    assert [t["target"] for t in doc["targets"]] == [1, 2, 3]
    assert np.allclose([t["uv"] for t in doc["targets"]], uv)
    assert all(t["state"] == "visible" for t in doc["targets"])
    out2 = tmp_path / "f.npy"
    assert main(["render", "--model", str(result_json), "--pose", "45", "30", "--out", str(out2),
                 "--seed", "3"]) == 0
    assert np.array_equal(np.load(out2), px)          # PNG is lossless, same seed same frame


def test_render_bad_input_exits_2(tmp_path, result_json, capsys):
    no_ext = tmp_path / "R.json"
    d = json.loads(result_json.read_text())
    del d["extrinsics"]
    no_ext.write_text(json.dumps(d))
    cases = [
        (["--model", str(no_ext), "--pose", "45", "30", "--out", str(tmp_path / "a.png")], "extrinsics"),
        (["--model", str(result_json), "--pose", "45", "30", "--out", str(tmp_path / "a.jpg")], "--out"),
        (["--model", str(tmp_path / "missing.json"), "--pose", "1", "2", "--out",
          str(tmp_path / "a.png")], "no such file"),
        (["--model", str(result_json), "--pose", "45", "30", "--temps", "300", "--out",
          str(tmp_path / "a.png")], "--temps"),
    ]
    for args, needle in cases:
        assert main(["render", *args]) == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err
