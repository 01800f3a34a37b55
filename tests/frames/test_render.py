"""The frame simulator: determinism, truth, physics (geometry, radiometry, PSF) and detector effects."""
import numpy as np
import pytest
from scipy.integrate import quad

from drivers.interfaces import Window
from host.calibration.simulation import pose_plan
from host.frames import DEFAULT_TEMPS_C, RenderSettings, defect_pixels, render_frame, spot_patches
from host.frames.psf import psf_samples, pixel_kernel
from host.frames.radiometry import band_radiance, spectral_radiance
from host.frames.render import noise_sigma_counts

POSE = (45.0, 30.0)   # all three targets visible (D1 ~52 deg, D2 ~48 deg, D3 ~50 deg)


def test_same_seed_same_frame_and_fixed_pattern_is_the_sensors(cam, ext):
    a = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=7)
    b = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=7)
    c = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=8)
    assert a.pixels.dtype == np.uint16 and a.pixels.shape == (288, 384)
    assert np.array_equal(a.pixels, b.pixels)
    d = a.pixels.astype(float) - c.pixels
    sigma = noise_sigma_counts(RenderSettings())
    # the two frames differ only by temporal noise (sqrt(2) sigma), the fixed pattern cancels
    assert 0.8 * np.sqrt(2) * sigma < np.std(d[100:110, 300:380]) < 1.6 * np.sqrt(2) * sigma + 0.5


def test_truth_is_the_exact_projection(cam, ext):
    f = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=0)
    X = ext.points_in_camera(np.array([POSE[0]]), np.array([POSE[1]]))[0]
    uv, _ = cam.project(X)
    for t in f.truth:
        assert t.uv == pytest.approx(tuple(uv[t.target - 1]), abs=1e-12)
        assert t.state == "visible" and t.observed


def test_the_paper_plan_observes_665_points(cam, ext):
    n = 0
    for wx, wz in zip(*pose_plan()):
        _, truths = spot_patches(cam, ext, DEFAULT_TEMPS_C, wx, wz)
        n += sum(t.observed for t in truths)
    assert n == 665


def test_band_radiance_is_planck_in_8_14_um():
    for t in (25.0, 350.0):
        ref, _ = quad(lambda lam: spectral_radiance(lam, t), 8e-6, 14e-6)
        assert band_radiance(t) == pytest.approx(ref, rel=1e-4)
    assert band_radiance(500.0) > band_radiance(200.0) > band_radiance(25.0)
    with pytest.raises(ValueError):
        band_radiance(5000.0)


def test_airy_psf_is_about_2_px_across():
    s = RenderSettings(aberration_sigma_px=0.0, psf_radius_px=6.0)
    psf = psf_samples(s, 6.0)
    ss = s.oversample
    J = (psf.shape[0] - 1) // 2
    r = np.hypot(*np.meshgrid(np.arange(-J, J + 1) / ss, np.arange(-J, J + 1) / ss))
    # first dark ring of the Airy pattern at 1.22 lambda N = 1.1 px (lambda 11 um, N 1.4, 17 um)
    inside = psf[r <= 1.1].sum()
    assert 0.75 < inside < 0.9
    E = pixel_kernel(RenderSettings())
    assert E.sum() / ss**2 == pytest.approx(1.0, abs=1e-9)


def test_spot_energy_matches_radiometry_and_centroid_matches_truth(cam, ext):
    s = RenderSettings.ideal()
    patches, truths = spot_patches(cam, ext, DEFAULT_TEMPS_C, *POSE, s)
    for p, t in zip(patches, truths):
        X = ext.points_in_camera(np.array([POSE[0]]), np.array([POSE[1]]))[0][t.target - 1]
        dist = np.linalg.norm(X)
        r = 0.5 * s.disc_diameter_m / s.length_unit_m
        # solid angle of the (nearly face-on) disc times the local pixels per steradian
        theta = np.radians(t.field_angle_deg)
        rho = cam.rho_of_theta(np.atleast_1d(theta))[0]
        d_rho = (cam.rho_of_theta(np.atleast_1d(theta + 1e-5))[0] - rho) / 1e-5
        px_per_sr = d_rho * rho / np.sin(theta) * cam.k
        area_px = np.pi * r**2 / dist**2 * px_per_sr
        dL = s.emissivity * (band_radiance(DEFAULT_TEMPS_C[t.target - 1]) - band_radiance(25.0))
        assert p.counts.sum() == pytest.approx(s.responsivity_counts * dL * area_px, rel=0.03)
        rows, cols = np.mgrid[0:p.counts.shape[0], 0:p.counts.shape[1]]
        uc = (p.counts * (cols + p.col0)).sum() / p.counts.sum()
        vc = (p.counts * (rows + p.row0)).sum() / p.counts.sum()
        assert np.hypot(uc - t.uv[0], vc - t.uv[1]) < 0.01


def test_hotter_target_brighter_and_saturation_clips(cam, ext):
    cold = render_frame(cam, ext, (200.0, 200.0, 200.0), *POSE, RenderSettings.ideal())
    hot = render_frame(cam, ext, (500.0, 500.0, 500.0), *POSE, RenderSettings.ideal())
    t = cold.truth[0]
    u, v = int(round(t.uv[0])), int(round(t.uv[1]))
    assert hot.pixels[v, u] > cold.pixels[v, u] + 1000
    sat = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, RenderSettings.ideal().replace(
        responsivity_counts=80.0))
    assert sat.pixels.max() == 16383
    assert (sat.pixels[v - 1:v + 2, u - 1:u + 2] == 16383).any()


def test_blind_centre_truncates_the_disc(cam, ext):
    _, tr = spot_patches(cam, ext, DEFAULT_TEMPS_C, 20.0, 100.0)
    t = tr[1]
    assert t.state == "truncated_blind" and 0.2 < t.visible_fraction < 0.8
    f = render_frame(cam, ext, DEFAULT_TEMPS_C, 0.0, 0.0, RenderSettings.ideal())
    assert all(t.state == "not_imaged" for t in f.truth)   # all three in the blind centre
    blind = f.pixels[140:150, 185:200].mean()
    scene = f.pixels[20:30, 185:200].mean()
    assert blind > scene + 20                               # the housing is warmer than the room


def test_border_truncation_state(cam, ext):
    _, tr = spot_patches(cam, ext, DEFAULT_TEMPS_C, 50.0, 110.0)
    assert tr[1].state == "truncated_border" and tr[1].visible_fraction < 0.5


def test_defects_are_where_the_sensor_map_says(cam, ext):
    s = RenderSettings()
    f = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, s, seed=3)
    (dr, dc), (hr, hc, hv) = defect_pixels(cam, s)
    assert len(dr) == s.n_dead_pixels and len(hr) == s.n_hot_pixels
    assert (f.pixels[dr, dc] == 0).all()
    assert np.array_equal(f.pixels[hr, hc], hv)


def test_ambient_gradient_follows_the_room(cam, ext):
    s = RenderSettings(netd_k=0.0, fpn_offset_counts=0.0, fpn_gain_rel=0.0, n_dead_pixels=0,
                       n_hot_pixels=0)
    a = render_frame(cam, ext, DEFAULT_TEMPS_C, 45.0, 0.0, s).pixels.astype(float)
    b = render_frame(cam, ext, DEFAULT_TEMPS_C, 45.0, 180.0, s).pixels.astype(float)
    region = (slice(10, 40), slice(100, 280))
    assert np.abs(a[region] - b[region]).max() > 20         # the camera turned: other walls
    flat = render_frame(cam, ext, DEFAULT_TEMPS_C, 45.0, 0.0, RenderSettings.ideal()).pixels
    assert np.ptp(flat[10:40, 100:150]) <= 1


def test_windows_are_crops_of_the_frame(cam, ext):
    wins = [Window(160, 15, 24, 24), Window(0, 0, 8, 8)]
    f = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=5, windows=wins)
    assert np.array_equal(f.window_pixels[0], f.pixels[15:39, 160:184])
    assert f.window_pixels[1].shape == (8, 8)
    with pytest.raises(ValueError, match="not inside"):
        render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, windows=[Window(380, 0, 10, 10)])


def test_glints_add_spots(cam, ext):
    import cv2

    def n_spots(px):
        m = (px > np.median(px) + 200).astype(np.uint8)
        return cv2.connectedComponents(m)[0] - 1

    plain = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, RenderSettings.ideal())
    glint = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, RenderSettings.ideal().replace(
        glints_per_target=1))
    assert n_spots(glint.pixels) > n_spots(plain.pixels) == 3


def test_settings_are_validated():
    with pytest.raises(ValueError, match="oversample"):
        RenderSettings(oversample=3)
    with pytest.raises(ValueError, match="emissivity"):
        RenderSettings(emissivity=1.5)
    with pytest.raises(ValueError, match="psf_model"):
        RenderSettings(psf_model="bessel")


def test_temps_must_match_targets(cam, ext):
    with pytest.raises(ValueError, match="one temperature per target"):
        render_frame(cam, ext, (300.0,), *POSE)


def test_windows_only_render_is_the_same_physics(cam, ext):
    wins = [Window(int(t.uv[0]) - 10, int(t.uv[1]) - 10, 21, 21)
            for t in render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE).truth]
    full = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=9, windows=wins)
    only = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=9, windows=wins, windows_only=True)
    again = render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, seed=9, windows=wins, windows_only=True)
    assert only.pixels is None and len(only.window_pixels) == 3
    sigma = noise_sigma_counts(RenderSettings())
    for a, b, c in zip(full.window_pixels, only.window_pixels, again.window_pixels):
        assert np.array_equal(b, c)                                   # deterministic
        d = a.astype(float) - b
        assert abs(d.mean()) < 0.5 and np.std(d) < 2.0 * sigma + 0.5  # only temporal noise differs
        assert a.max() > 3000 and abs(int(a.max()) - int(b.max())) < 20
    with pytest.raises(ValueError, match="at least one window"):
        render_frame(cam, ext, DEFAULT_TEMPS_C, *POSE, windows_only=True)


def test_settings_from_a_config_mapping():
    from host.errors import ConfigError

    s = RenderSettings.from_dict({"netd_k": 0.08, "ambient_gradient_k": [0, 0, 1]}, "sim.yaml")
    assert s.netd_k == 0.08 and s.ambient_gradient_k == (0, 0, 1)
    hash(s)                                             # still hashable (render caches by it)
    with pytest.raises(ConfigError, match="sim.yaml.*frames.netd"):
        RenderSettings.from_dict({"netd": 0.1}, "sim.yaml")
    with pytest.raises(ConfigError, match="emissivity"):
        RenderSettings.from_dict({"emissivity": 2.0}, "sim.yaml")


def test_printed_and_correct_offset_forms_render_the_same_frame(cam, ext):
    from host.calibration.geometry import R_C_P
    from host.calibration.simulation import Extrinsics

    R = R_C_P(ext.alpha_deg, ext.beta_deg, ext.phi_deg)
    correct = Extrinsics(ext.targets, R.T @ ext.camera_xyz, ext.alpha_deg, ext.beta_deg,
                         ext.phi_deg, "correct")                  # t = R_C_P P_X_C
    a = render_frame(cam, ext, DEFAULT_TEMPS_C, 60.0, 100.0, seed=4)
    b = render_frame(cam, correct, DEFAULT_TEMPS_C, 60.0, 100.0, seed=4)
    assert np.abs(a.pixels.astype(int) - b.pixels).max() <= 1
    for ta, tb in zip(a.truth, b.truth):
        assert ta.state == tb.state and np.allclose(ta.uv, tb.uv, equal_nan=True)
