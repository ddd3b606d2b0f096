"""Wind: Dryden intensities and scales, statistics of a realisation, gust shape, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, signal

from terrainflight.config import GustConfig, WindConfig
from terrainflight.sim.wind import FT, KNOT, DrydenParams, DrydenTurbulence, Gust, Wind

LIGHT_W20 = 15 * KNOT


def test_low_altitude_parameters_follow_mil_f_8785c() -> None:
    h_ft = 164.0  # 50 m
    p = DrydenParams.low_altitude(LIGHT_W20, h_ft * FT, 4.0)
    den = 0.177 + 0.000823 * h_ft
    assert p.sigma[2] == pytest.approx(0.1 * LIGHT_W20)
    assert p.sigma[0] == pytest.approx(0.1 * LIGHT_W20 / den**0.4)
    assert p.sigma[1] == p.sigma[0]
    assert p.length[2] == pytest.approx(h_ft * FT)
    assert p.length[0] == pytest.approx(h_ft / den**1.2 * FT)
    # light turbulence: 15 knots at 20 ft gives sigma_w = 0.77 m/s
    assert p.sigma[2] == pytest.approx(0.772, abs=1e-3)


def test_scales_grow_with_height_and_clamp_below_ten_feet() -> None:
    low = DrydenParams.low_altitude(LIGHT_W20, 1.0, 4.0)
    ten_ft = DrydenParams.low_altitude(LIGHT_W20, 10 * FT, 4.0)
    high = DrydenParams.low_altitude(LIGHT_W20, 100.0, 4.0)
    assert low == ten_ft
    assert high.length[0] > ten_ft.length[0] and high.length[2] > ten_ft.length[2]
    assert high.sigma[0] < ten_ft.sigma[0]  # horizontal intensity falls toward sigma_w with height


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_spectrum_integrates_to_the_variance(axis: int) -> None:
    p = DrydenParams.low_altitude(LIGHT_W20, 3.0, 4.0)
    val, _ = integrate.quad(lambda f: float(p.psd(axis, np.array(f))), 0, np.inf, limit=200)
    assert val == pytest.approx(p.sigma[axis] ** 2, rel=1e-4)


@pytest.fixture(scope="module")
def long_realisation() -> tuple[DrydenParams, DrydenTurbulence]:
    params = DrydenParams.low_altitude(LIGHT_W20, 3.0, 4.0)
    turb = DrydenTurbulence(params, 0.05, 20000.0, np.random.default_rng(7), (4.0, 0.0, 0.0))
    return params, turb


def test_realisation_has_the_specified_standard_deviations(long_realisation) -> None:
    params, turb = long_realisation
    # 20000 s holds ~3500 correlation times of u (L/V = 5.8 s): the std estimate is good to ~2 %
    std = turb.uvw.std(axis=0)
    np.testing.assert_allclose(std, params.sigma, rtol=0.06)
    assert np.all(np.abs(turb.uvw.mean(axis=0)) < 0.1 * np.asarray(params.sigma))


def test_realisation_has_the_dryden_spectrum(long_realisation) -> None:
    params, turb = long_realisation
    fs = 1.0 / turb.dt_s
    f, pxx = signal.welch(turb.uvw, fs=fs, nperseg=8192, axis=0)
    for axis in range(3):
        # compare band averages (10 bins each) between 0.03 and 2 Hz
        band = (f > 0.03) & (f < 2.0)
        idx = np.flatnonzero(band)
        n = idx.size // 10 * 10
        meas = pxx[idx[:n], axis].reshape(-1, 10).mean(axis=1)
        model = params.psd(axis, f[idx[:n]]).reshape(-1, 10).mean(axis=1)
        ratio = meas / model
        assert np.all(np.abs(ratio - 1) < 0.2), (axis, ratio)
        assert abs(np.mean(ratio) - 1) < 0.06, (axis, np.mean(ratio))


def test_longitudinal_autocorrelation_is_exponential(long_realisation) -> None:
    params, turb = long_realisation
    u = turb.uvw[:, 0] - turb.uvw[:, 0].mean()
    lag_s = 2.0
    k = round(lag_s / turb.dt_s)
    rho = float(np.mean(u[:-k] * u[k:]) / np.var(u))
    expected = math.exp(-lag_s * params.speed_mps / params.length[0])
    assert rho == pytest.approx(expected, abs=0.04)


def test_realisation_is_stationary_from_the_first_sample() -> None:
    params = DrydenParams.low_altitude(LIGHT_W20, 3.0, 4.0)
    first = np.array(
        [DrydenTurbulence(params, 0.01, 0.05, np.random.default_rng(s)).uvw[0] for s in range(600)]
    )
    # std of a 600-sample std estimate is ~3 %
    np.testing.assert_allclose(first.std(axis=0), params.sigma, rtol=0.12)


def test_turbulence_axes_follow_the_mean_wind() -> None:
    params = DrydenParams.low_altitude(LIGHT_W20, 3.0, 4.0)
    turb = DrydenTurbulence(params, 0.05, 10.0, np.random.default_rng(1), (0.0, 4.0, 0.0))
    np.testing.assert_allclose(turb.axes[:, 0], [0.0, 1.0, 0.0], atol=1e-12)  # u points north
    np.testing.assert_allclose(turb.samples[:, 1], turb.uvw[:, 0], atol=1e-12)
    np.testing.assert_allclose(turb.samples[:, 2], turb.uvw[:, 2], atol=1e-12)


def test_gust_is_one_minus_cosine() -> None:
    g = Gust.from_config(GustConfig(t_s=2.0, duration_s=4.0, amplitude_mps=3.0, direction_deg=90.0))
    t = np.array([0.0, 1.99, 2.0, 3.0, 4.0, 5.0, 6.0, 6.01, 9.0])
    v = g.velocity(t)
    np.testing.assert_allclose(v[:, 0], 0.0, atol=1e-12)  # blows toward north
    np.testing.assert_allclose(v[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(v[:, 1], [0, 0, 0, 1.5, 3.0, 1.5, 0, 0, 0], atol=1e-12)
    # smooth start: the slope is zero at the onset
    dv = (g.velocity(2.001) - g.velocity(2.0))[1] / 0.001
    assert abs(dv) < 0.01


def test_wind_from_config_is_seeded_and_sums_its_parts() -> None:
    cfg = WindConfig(
        mean_mps=(4.0, 0.0, 0.0),
        turbulence="light",
        gusts=[GustConfig(t_s=1.0, duration_s=2.0, amplitude_mps=2.0)],
        seed=3,
    )
    a = Wind.from_config(cfg, 0.01, 10.0)
    b = Wind.from_config(cfg, 0.01, 10.0)
    c = Wind.from_config(cfg.model_copy(update={"seed": 4}), 0.01, 10.0)
    ta, tb, tc = (w.table(0.01, 1000) for w in (a, b, c))
    np.testing.assert_array_equal(ta, tb)
    assert np.max(np.abs(ta - tc)) > 0.1
    t = np.arange(1000) * 0.01
    assert a.turbulence is not None
    parts = a.mean + a.turbulence.velocity(t) + a.gusts[0].velocity(t)
    np.testing.assert_allclose(ta, parts, atol=1e-12)
    np.testing.assert_allclose(a.velocity(t), ta, atol=1e-12)
    desc = a.describe()
    assert desc["config"]["seed"] == 3 and desc["config"]["turbulence"] == "light"
    assert desc["turbulence"]["sigma_mps"][2] == pytest.approx(0.1 * LIGHT_W20)


def test_calm_and_mean_only_wind_are_constant() -> None:
    assert np.all(Wind.calm().table(0.0025, 10) == 0.0)
    w = Wind.from_config(WindConfig(mean_mps=(1.0, 2.0, 0.0)), 0.0025, 1.0)
    np.testing.assert_array_equal(w.table(0.0025, 5), np.tile([1.0, 2.0, 0.0], (5, 1)))
    assert w.describe()["turbulence"] is None
