"""One harness for every camera model: round trips, analytic Jacobians against finite differences,
root choice over the whole field (past 90 deg), and OCamCalib agreement on real camera files."""
import numpy as np
import pytest

from calib_reference import OCAM_FILES, image_grid, ocam_cam2world, ocam_world2cam_exact
from host.calibration.models import (TABLE2_TRUE_INTRINSICS, EquidistantModel, OCamModel,
                                     ScaramuzzaModel, camera_to_ocam_frame, fit_invpol,
                                     scaramuzza_to_ocam)
from host.calibration.obsio import format_ocam_txt, load_model, parse_ocam_txt


def _models():
    out = [("equidistant", EquidistantModel.from_mm(190.0, 140.0)),
           ("table2", TABLE2_TRUE_INTRINSICS),
           ("scaramuzza_N6", ScaramuzzaModel(180.0, 150.0, 0.99, -0.01,
                                             (136.0, -0.002, 1e-6, -1.5e-8, 2e-11, -1e-14))),
           ("table2_as_ocam", scaramuzza_to_ocam(TABLE2_TRUE_INTRINSICS))]
    out += [(f.name.split("_")[0], load_model(f)) for f in OCAM_FILES]
    return out


MODELS = _models()


def _rays_through_image(model, n=21):
    """Rays of pixels over the whole image (so every ray has a projection)."""
    return model.unproject(image_grid(model.width, model.height, n))


@pytest.mark.parametrize("name,model", MODELS, ids=[m[0] for m in MODELS])
def test_round_trip_pixel_ray_pixel(name, model):
    uv = image_grid(model.width, model.height)
    rays = model.unproject(uv)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    back, valid = model.project(rays * 3.7)         # scale must not matter
    keep = np.hypot(uv[:, 0] - model.params[0], uv[:, 1] - model.params[1]) > 1.0
    assert valid[keep].all()
    assert np.max(np.abs(back[keep] - uv[keep])) < 1e-8


@pytest.mark.parametrize("name,model", MODELS, ids=[m[0] for m in MODELS])
def test_jacobians_match_finite_differences(name, model):
    X = _rays_through_image(model, 9) * 2.0
    r = np.hypot(X[:, 0], X[:, 1])
    X = X[r > 0.05 * np.linalg.norm(X, axis=1)]
    uv, valid, J_X, J_p = model.project_jac(X)
    assert valid.all()
    assert J_X.shape == (len(X), 2, 3) and J_p.shape == (len(X), 2, len(model.params))
    h = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        num = (model.project(X + d)[0] - model.project(X - d)[0]) / (2 * h)
        assert np.allclose(J_X[:, :, i], num, rtol=1e-5, atol=1e-4 * np.abs(J_X).max())
    p = model.params
    for i, pname in enumerate(model.param_names):
        # a step that moves the pixels by about 1e-3 px (chosen from the column's size)
        step = 1e-3 / max(float(np.abs(J_p[:, :, i]).max()), 1e-12)
        pp, pm = p.copy(), p.copy()
        pp[i] += step
        pm[i] -= step
        num = (model.with_params(pp).project(X)[0] - model.with_params(pm).project(X)[0]) / (2 * step)
        scale = max(np.abs(num).max(), np.abs(J_p[:, :, i]).max(), 1e-300)
        assert np.max(np.abs(J_p[:, :, i] - num)) / scale < 1e-5, pname


def test_scaramuzza_project_is_smallest_positive_root_over_the_field():
    m = TABLE2_TRUE_INTRINSICS
    th = np.radians(np.linspace(0.5, 95.0, 200))
    X = np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], -1)
    uv, valid = m.project(X)
    ref = []
    for t in th:  # rho cos(t) - P(rho) sin(t) = 0, smallest positive real root
        coef = -np.sin(t) * m.poly_full()
        coef[1] += np.cos(t)
        roots = np.polynomial.polynomial.polyroots(coef)
        real = roots[(np.abs(roots.imag) < 1e-9) & (roots.real > 0)].real
        ref.append(real.min() if real.size else np.nan)
    rho = (uv[:, 0] - m.u0) / m.k
    ok = np.isfinite(ref)
    assert ok[th < np.radians(90)].all()
    assert np.allclose(rho[ok], np.array(ref)[ok], atol=1e-7)
    assert np.array_equal(valid, ok)


def test_scaramuzza_past_90_degrees():
    """A lens whose field reaches past 90 deg (P(rho) < 0 at the edge) projects rays behind."""
    m = ScaramuzzaModel(500.0, 500.0, 1.0, 0.0, (300.0, -0.0012, 0.0, 0.0), 1000, 1000)
    th = np.radians([60.0, 89.0, 90.0, 100.0, 110.0])
    X = np.stack([np.sin(th), np.zeros_like(th), np.cos(th)], -1)
    uv, valid = m.project(X)
    assert valid.all()
    rays = m.unproject(uv)
    assert np.allclose(rays, X, atol=1e-10)


def test_ocam_exact_world2cam_and_cam2world(ocam_file):
    """The acceptance check: project == OCamCalib's exact world2cam to 1e-6 px and unproject ==
    cam2world to 1e-9 over the image, including the kodak camera's field past 90 deg."""
    model = load_model(ocam_file)
    uv = image_grid(model.width, model.height, 31)
    rc = uv[:, ::-1]
    args = (model.ss, model.xc, model.yc, model.c, model.d, model.e)
    ref_rays = ocam_cam2world(rc, *args)
    assert np.max(np.abs(model.unproject(uv) - ref_rays)) < 1e-9
    ref_rc = ocam_world2cam_exact(ref_rays, *args)
    ours, valid = model.project(ref_rays)
    ok = np.isfinite(ref_rc).all(1)
    assert ok.mean() > 0.99 and np.array_equal(valid, ok)
    assert np.max(np.abs(ours[ok][:, ::-1] - ref_rc[ok])) < 1e-6


def test_kodak_file_reaches_past_90_degrees():
    kodak = [f for f in OCAM_FILES if "kodak" in f.name][0]
    model = load_model(kodak)
    rays = model.unproject(image_grid(model.width, model.height, 41))
    theta = np.degrees(np.arctan2(np.hypot(rays[:, 0], rays[:, 1]), -rays[:, 2]))  # from -z
    assert theta.max() > 90.0
    back, valid = model.project(rays)
    assert valid.all()


def test_ocam_file_round_trip_is_exact(ocam_file):
    model = load_model(ocam_file)
    again = parse_ocam_txt(format_ocam_txt(model))
    assert again == model
    uv = image_grid(model.width, model.height)
    assert np.array_equal(again.unproject(uv), model.unproject(uv))


def test_fast_world2cam_of_the_file_is_close_to_exact(ocam_file):
    """The file's own invpol (OCamCalib's fast world2cam) agrees with the exact root to the
    accuracy OCamCalib fitted it (well under a pixel) over the image."""
    model = load_model(ocam_file)
    rays = model.unproject(image_grid(model.width, model.height, 21))
    exact, valid = model.project(rays)
    assert np.nanmax(np.abs(model.project_fast(rays) - exact)) < 0.5


def test_scaramuzza_to_ocam_is_exact_and_invpol_fits():
    m = TABLE2_TRUE_INTRINSICS
    o = scaramuzza_to_ocam(m)
    X = m.unproject(image_grid(m.width, m.height))
    assert np.max(np.abs(o.project(camera_to_ocam_frame(X))[0] - m.project(X)[0])) < 1e-9
    assert np.allclose(camera_to_ocam_frame(o.unproject(image_grid(m.width, m.height))), X, atol=1e-12)
    invpol, err = fit_invpol(o, 1e-3)
    assert err < 1e-3
    o2 = OCamModel(o.xc, o.yc, o.c, o.d, o.e, o.ss, o.width, o.height, invpol)
    fast = o2.project_fast(camera_to_ocam_frame(X))
    assert np.max(np.abs(fast - m.project(X)[0])) < 2e-3


def _centre_uv(model):
    """(u, v) of the principal point: (u0, v0) for ours, (yc, xc) for OCamCalib's (x = row)."""
    return np.array([model.yc, model.xc]) if isinstance(model, OCamModel) else \
        np.array([model.u0, model.v0])


@pytest.mark.parametrize("name,model", MODELS, ids=[m[0] for m in MODELS])
def test_ray_on_the_optical_axis_projects_to_the_centre(name, model):
    """r = 0 exactly: the centre (the firmware's answer), valid, with finite Jacobians that match
    finite differences (the limit rho / r -> d rho / dr)."""
    axis = np.array([[0.0, 0.0, -2.0]]) if isinstance(model, OCamModel) else np.array([[0.0, 0.0, 2.0]])
    uv, valid = model.project(axis)
    assert valid.all()
    assert np.array_equal(uv[0], _centre_uv(model))
    assert np.allclose(model.unproject(uv)[0], axis[0] / 2.0, atol=1e-12)
    _, valid, J_X, J_p = model.project_jac(axis)
    assert valid.all() and np.isfinite(J_X).all() and np.isfinite(J_p).all()
    h = 1e-6
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        num = (model.project(axis + d)[0] - model.project(axis - d)[0]) / (2 * h)
        assert np.allclose(J_X[:, :, i], num, rtol=1e-6, atol=1e-6 * np.abs(J_X).max()), i
    behind = -axis                      # straight backwards: no image point
    assert not model.project(behind)[1].any()


def test_rho_of_theta_accepts_scalars_and_keeps_shapes():
    m = TABLE2_TRUE_INTRINSICS
    th = np.radians([[10.0, 45.0], [80.0, 95.0]])
    rho = m.rho_of_theta(th)
    assert rho.shape == (2, 2)
    one = m.rho_of_theta(float(th[0, 1]))
    assert isinstance(one, float) and one == rho[0, 1]
    assert m.rho_of_theta(0.0) == 0.0
    # the root: rho cos(theta) = P(rho) sin(theta)
    assert one * np.cos(th[0, 1]) == pytest.approx(m.P(one) * np.sin(th[0, 1]), abs=1e-9)
