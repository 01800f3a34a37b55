"""The calibration subcommands end to end through the `irhs` entry point (subprocesses)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from calib_reference import OCAM_FILES, image_grid, ocam_cam2world, ocam_world2cam_exact
from host.calibration.obsio import format_obs_csv, load_model
from host.calibration.simulation import simulate


def irhs(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "host.cli", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def obs_csv(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    noisy, _ = simulate(0.3, 21)
    p = d / "obs.csv"
    p.write_text(format_obs_csv(noisy))
    return p


def _rows(a):
    return "".join(",".join(repr(float(v)) for v in row) + "\n" for row in a)


def _one_line_error(r, code=2):
    assert r.returncode == code, r.stderr
    assert "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    return lines[0]


def test_calibrate_writes_result_then_export_project_unproject(obs_csv, tmp_path):
    out = tmp_path / "result.json"
    r = irhs("calibrate", obs_csv, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "converged" in r.stdout
    doc = json.loads(out.read_text())
    assert doc["converged"] and doc["n_points"] == 665
    assert doc["mre_px"] == pytest.approx(0.3, rel=0.1)
    assert doc["intrinsics"]["u0"] == pytest.approx(195.0, abs=10)

    # project / unproject through RESULT.json, then the exported calib_results.txt agrees
    model = load_model(out)
    uv = image_grid(384, 288, 7)[1:]
    rays = model.unproject(uv)
    (tmp_path / "rays.csv").write_text("x,y,z\n" + _rows(rays))
    (tmp_path / "px.csv").write_text("u,v\n" + _rows(uv))
    r = irhs("project", out, tmp_path / "rays.csv")
    assert r.returncode == 0, r.stderr
    got = np.loadtxt(r.stdout.splitlines()[1:], delimiter=",")
    assert r.stdout.splitlines()[0] == "u,v" and np.max(np.abs(got - uv)) < 1e-9
    r = irhs("unproject", out, tmp_path / "px.csv")
    got = np.loadtxt(r.stdout.splitlines()[1:], delimiter=",")
    assert r.stdout.splitlines()[0] == "x,y,z" and np.max(np.abs(got - rays)) < 1e-12

    txt = tmp_path / "calib_results.txt"
    r = irhs("export-ocam", out, "--out", txt)
    assert r.returncode == 0, r.stderr
    ocam = load_model(txt)
    # in OCamCalib's frame: x = our Y, y = our X, z = -Z; pixels identical
    M = np.stack([rays[:, 1], rays[:, 0], -rays[:, 2]], -1)
    ref = ocam_world2cam_exact(M, ocam.ss, ocam.xc, ocam.yc, ocam.c, ocam.d, ocam.e)
    assert np.max(np.abs(ref[:, ::-1] - uv)) < 1e-6
    assert np.max(np.abs(ocam.project_fast(M) - uv)) < 1e-2


@pytest.mark.parametrize("path", OCAM_FILES, ids=[f.name.split("_")[0] for f in OCAM_FILES])
def test_project_unproject_with_ocamcalib_files(path, tmp_path):
    m = load_model(path)
    uv = image_grid(m.width, m.height, 9)
    ref_rays = ocam_cam2world(uv[:, ::-1], m.ss, m.xc, m.yc, m.c, m.d, m.e)
    (tmp_path / "px.csv").write_text("u,v\n" + _rows(uv))
    r = irhs("unproject", path, tmp_path / "px.csv")
    assert r.returncode == 0, r.stderr
    rays = np.loadtxt(r.stdout.splitlines()[1:], delimiter=",")
    assert np.max(np.abs(rays - ref_rays)) < 1e-9
    (tmp_path / "rays.csv").write_text("x,y,z\n" + _rows(rays))
    r = irhs("project", path, tmp_path / "rays.csv")
    got = np.loadtxt(r.stdout.splitlines()[1:], delimiter=",")
    ref_rc = ocam_world2cam_exact(ref_rays, m.ss, m.xc, m.yc, m.c, m.d, m.e)
    assert np.max(np.abs(got - ref_rc[:, ::-1])) < 1e-6


def test_bad_inputs_exit_2_with_one_line(obs_csv, tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("pose,omega_x_deg,omega_z_deg,target,u,v\n0,0,0,1,1,2\n0,0,0,1,3,4\n")
    line = _one_line_error(irhs("calibrate", bad, "--out", tmp_path / "r.json"))
    assert "bad.csv:3" in line and "duplicate" in line
    bad.write_text("pose,omega_x_deg,omega_z_deg,target,u,v\n" +
                   "".join(f"{i},0,{10 * i},1,{100 + i},{50 + i}\n" for i in range(5)))
    line = _one_line_error(irhs("calibrate", bad, "--out", tmp_path / "r.json"))
    assert "bad.csv" in line and "too few points" in line
    line = _one_line_error(irhs("calibrate", tmp_path / "none.csv", "--out", tmp_path / "r.json"))
    assert "none.csv" in line and "no such file" in line
    g = tmp_path / "g.json"
    g.write_text('{"u0": "centre"}')
    line = _one_line_error(irhs("calibrate", obs_csv, "--guess", g, "--out", tmp_path / "r.json"))
    assert "g.json" in line and "'u0'" in line
    line = _one_line_error(irhs("fig8", "--sigmas", "2:1:0.1", "--out", tmp_path / "f.json"))
    assert "--sigmas" in line
    (tmp_path / "rays.csv").write_text("x,y\n1,2\n")
    line = _one_line_error(irhs("project", OCAM_FILES[0], tmp_path / "rays.csv"))
    assert "rays.csv" in line and "'z'" in line
    assert not (tmp_path / "r.json").exists()


def test_not_converged_exits_1_and_still_writes(obs_csv, tmp_path):
    out = tmp_path / "r.json"
    r = irhs("calibrate", obs_csv, "--out", out, "--max-evals", "3")
    assert r.returncode == 1
    assert "did not converge" in r.stderr and "Traceback" not in r.stderr
    assert json.loads(out.read_text())["converged"] is False


def test_fig8_small_run_writes_json_and_png(tmp_path):
    out, png = tmp_path / "fig8.json", tmp_path / "fig8.png"
    r = irhs("fig8", "--runs", "3", "--sigmas", "0.5,2", "--workers", "1", "--out", out, "--plot", png)
    assert r.returncode == 0, r.stderr
    d = json.loads(out.read_text())
    for k in ("sigmas", "rre_optimal", "rre_preliminary", "rre_limit", "converged"):
        assert len(d[k]) == 2
    assert d["runs"] == 3 and d["n_points"] == 665 and d["p"] == 22 and d["converged"] == [3, 3]
    assert d["rre_limit"][1] == pytest.approx(2 * np.sqrt(22 / 1330))
    assert 0.7 < d["rre_optimal"][1] / d["rre_limit"][1] < 1.3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_calibrate_solver_option_gives_the_same_fit(obs_csv, tmp_path):
    """--solver lm (scipy's MINPACK, the reference) and the default dense solver: same fit."""
    docs = {}
    for solver in ("dense", "lm"):
        out = tmp_path / f"{solver}.json"
        r = irhs("calibrate", obs_csv, "--out", out, "--solver", solver)
        assert r.returncode == 0, r.stderr
        docs[solver] = json.loads(out.read_text())
    assert docs["dense"]["mre_px"] == pytest.approx(docs["lm"]["mre_px"], rel=3e-3)
    out = tmp_path / "numpy.json"
    r = irhs("calibrate", obs_csv, "--out", out, "--kernel", "numpy")
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["mre_px"] == pytest.approx(docs["dense"]["mre_px"], rel=1e-6)
    r = irhs("calibrate", obs_csv, "--out", tmp_path / "x.json", "--solver", "qr")
    assert r.returncode == 2 and "--solver" in r.stderr and "Traceback" not in r.stderr
