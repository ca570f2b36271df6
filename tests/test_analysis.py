"""granjax.run.analysis: recorded frames to local rheology, on synthetic results files whose
answer is known in closed form.

The packing is a square lattice of touching discs (spacing a = d), so the solid fraction is
pi/4 and the contact stress of prescribed neighbour forces is exact: a right neighbour
pushing with f = (-P a, s a) and a top neighbour with f = (s a, -P a) give
sigma = [[-P, s], [s, -P]] per unit depth (virial over the cell a^2), i.e. pressure P, shear
stress s and mu = s / P. Velocities are a rigid translation (zero strain rate and kinetic
stress) or the simple shear v_x = gamma_dot y, whose I = gamma_dot d / sqrt(P / rho_s) and
I_v = eta_f gamma_dot / P are known analytically.
"""

from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from granjax import cli
from granjax.config import ConfigError
from granjax.output import io
from granjax.run import analysis

RADIUS = 2.5e-3             # [m]
DENSITY = 1180.0            # rho_s [kg/m^3]
NX, NY = 30, 16             # lattice 15 cm x 8 cm
TANK = (0.2, 0.1)           # [m]
PRESSURE = 200.0            # [Pa]
SHEAR = 60.0                # [Pa], mu = 0.3
N_FRAMES = 3
DT_FRAME = 0.01             # [s]


def _lattice_file(path: Path, velocity: tuple[float, float] = (0.0, 0.0),
                  shear_rate: float = 0.0, viscosity: float | None = None) -> Path:
    a = 2 * RADIUS
    ix, iy = np.meshgrid(np.arange(NX), np.arange(NY), indexing="ij")
    base = np.stack([(ix.ravel() + 0.5) * a, (iy.ravel() + 0.5) * a], axis=1)
    n = base.shape[0]
    index = ix.ravel() * NY + iy.ravel()
    pairs, forces = [], []
    for i in range(n):
        gx, gy = divmod(i, NY)
        if gx + 1 < NX:
            pairs.append((i, index[(gx + 1) * NY + gy]))
            forces.append((-PRESSURE * a, SHEAR * a))
        if gy + 1 < NY:
            pairs.append((i, i + 1))
            forces.append((SHEAR * a, -PRESSURE * a))
    pairs, forces = np.asarray(pairs), np.asarray(forces)
    pad = 7  # padded slots carry garbage that must be ignored
    c = pairs.shape[0] + pad
    contact_i = np.concatenate([pairs[:, 0], np.zeros(pad, int)]).astype(np.int32)
    contact_j = np.concatenate([pairs[:, 1], np.full(pad, -1)]).astype(np.int32)
    force = np.concatenate([forces, np.full((pad, 2), 1e6)])
    valid = np.arange(c) < pairs.shape[0]

    times = np.arange(N_FRAMES) * DT_FRAME
    vel = np.asarray(velocity)[None, :] + np.stack(
        [shear_rate * base[:, 1], np.zeros(n)], axis=1)
    position = np.stack([base + np.asarray(velocity) * t for t in times])
    branch = position[:, contact_j.clip(0)] - position[:, contact_i]
    mass = np.full(n, DENSITY * math.pi * RADIUS ** 2)  # disc_depth = 1 m
    toml = '[scene]\nkind = "dry_collapse"\nname = "lattice"\n'
    if viscosity is not None:
        toml = (f'[scene]\nkind = "immersed_collapse"\nname = "lattice_{viscosity:g}"\n'
                f'[fluid]\nviscosity = {viscosity}\n')
    frames = {
        "position": position, "velocity": np.broadcast_to(vel, position.shape),
        "angular_velocity": np.zeros((N_FRAMES, n, 1)),
        "contact_i": np.broadcast_to(contact_i, (N_FRAMES, c)),
        "contact_j": np.broadcast_to(contact_j, (N_FRAMES, c)),
        "contact_force": np.broadcast_to(force, (N_FRAMES, c, 2)), "contact_branch": branch,
        "contact_valid": np.broadcast_to(valid, (N_FRAMES, c)),
        "contact_count": np.full(N_FRAMES, pairs.shape[0], np.int32)}
    return io.write_run(path, config_text=toml, frames=frames, times=times,
                        attrs={"dimension": 2, "tank": np.asarray(TANK),
                               "column_length": NX * a, "column_height": NY * a},
                        extra={"radius": np.full(n, RADIUS), "mass": mass})


def _interior(samples: analysis.RVEData) -> np.ndarray:
    """RVEs whose kernel support (3 w = 15 mm) lies inside the lattice."""
    x, y = samples.position[:, 0], samples.position[:, 1]
    margin = 0.016
    return ((x > margin) & (x < NX * 2 * RADIUS - margin) & (y > margin)
            & (y < NY * 2 * RADIUS - margin))


def test_translating_lattice_has_no_shear_rate_temperature_or_selected_rve(tmp_path):
    path = _lattice_file(tmp_path / "translate.h5", velocity=(0.3, -0.1))
    info, samples, shape = analysis.analyse_run(path)
    assert shape == (20, 10) and len(samples) == N_FRAMES * 200
    assert info.viscosity == 0 and info.particle_density == pytest.approx(DENSITY)
    inner = _interior(samples)
    # Affine motion: the corrected kernel gradient is exact, the fluctuations vanish
    # (measured: |gamma_dot| 1.6e-14 1/s, T 7.7e-33, P to 4.3e-4: kernel quadrature).
    assert np.max(np.abs(samples.shear_rate[inner])) < 1e-12
    assert np.max(samples.granular_temperature[inner]) < 1e-30
    np.testing.assert_allclose(samples.pressure[inner], PRESSURE, rtol=2e-3)
    assert not samples.selected.any()  # G = 0 < 1e-3: below the rate-law range


@pytest.mark.parametrize("viscosity", [None, 0.1])
def test_sheared_lattice_gives_analytic_solid_fraction_friction_and_numbers(tmp_path, viscosity):
    rate = 5.0  # [1/s]
    path = _lattice_file(tmp_path / "shear.h5", shear_rate=rate, viscosity=viscosity)
    info, samples, _ = analysis.analyse_run(path, window=1, frames_per_chunk=2)
    eta = viscosity or 0.0
    inner = _interior(samples)
    assert inner.sum() == N_FRAMES * 11 * 4
    s = samples.take(inner)
    d = 2 * RADIUS
    i_exact = rate * d / math.sqrt(PRESSURE / DENSITY)
    # Kernel sums on a lattice of spacing d with w = d: quadrature error, measured 1.1e-3
    # (phi), 4.3e-4 (P, I_v), 2.1e-4 (I). mu = tau / P is a ratio of sums with the same
    # weights and gamma_dot is exact for affine shear: both measured at rounding, 3e-16 and
    # 9e-16.
    np.testing.assert_allclose(s.solid_fraction, math.pi / 4, rtol=2e-3)
    np.testing.assert_allclose(s.pressure, PRESSURE, rtol=2e-3)
    np.testing.assert_allclose(s.friction, SHEAR / PRESSURE, rtol=1e-12)
    np.testing.assert_allclose(s.shear_rate, rate, rtol=1e-12)
    np.testing.assert_allclose(s.inertial, i_exact, rtol=2e-3)
    np.testing.assert_allclose(s.viscous, eta * rate / PRESSURE, rtol=2e-3, atol=1e-15)
    # Affine shear has no fluctuation: the total stress is the contact stress (measured:
    # equal, T 3.6e-33).
    np.testing.assert_allclose(s.friction_total, s.friction, rtol=1e-12)
    assert np.all(s.granular_temperature < 1e-30)
    assert s.selected.all() and np.all(s.viscosity == eta)
    np.testing.assert_allclose(np.unique(s.time), np.arange(N_FRAMES) * DT_FRAME)
    # A two-frame window of a steady state gives the same answer.
    _, windowed, _ = analysis.analyse_run(path, window=2)
    inner_w = _interior(windowed)
    np.testing.assert_allclose(windowed.inertial[inner_w], i_exact, rtol=2e-3)
    assert np.unique(windowed.window).size == 1  # the third frame does not fill a window


def test_report_writes_every_figure_fits_and_samples(tmp_path):
    paths = [_lattice_file(tmp_path / "dry.h5", shear_rate=2.0),
             _lattice_file(tmp_path / "visc.h5", shear_rate=8.0, viscosity=0.1),
             _lattice_file(tmp_path / "still.h5", velocity=(0.1, 0.0))]
    out = tmp_path / "report"
    report = analysis.write_report(paths, out, iterations=5, field_time=0.01,
                                   log=lambda _: None)
    infos = report["infos"]
    assert [i.viscosity for i in infos] == [0.0, 0.0, 0.1]
    names = {p.name for p in report["figures"]}
    for expected in ("fig4a_mu_I.png", "fig4b_mu_Iv.png", "fig5a_mu_G.png",
                     "fig5b_kinetic_effects.png", "fig5c_muT_GT.png", "fig6_B_C.png",
                     "fig3_regime_map.png", "fig7_settling.png", "fig2c_mu_field_lattice.png",
                     "fig2d_T_field_lattice.png"):
        assert expected in names
    assert all(p.stat().st_size > 1000 for p in report["figures"])
    table = (out / "fits.md").read_text()
    assert "mu(K)" in table
    assert (out / "fits.csv").read_text().startswith("law,fit_scope,run")
    with io.open_results(out / "rve_samples.h5") as fh:
        assert fh["friction"].shape == (3 * N_FRAMES * 200,)
        assert fh["runs/02"].attrs["viscosity"] == 0.1
        selected = fh["selected"][()]
        g_total = fh["g_total"][()][selected]
        mu_total = fh["friction_total"][()][selected]
        run = fh["run"][()][selected]
        position = fh["position"][()][selected]
    # The paper row is the seed paper's law with its constants, evaluated here from the
    # paper's text (mu_T = mu_c + (mu_F - mu_c) / (G_0 / G_T + 1), mu_c = 0.34, mu_F = 0.7,
    # G_0 = 0.054), not from granjax: its RMS over the selected samples must be the table's.
    paper = 0.34 + (0.7 - 0.34) / (0.054 / g_total + 1.0)
    rms = float(np.sqrt(np.mean((paper - mu_total) ** 2)))
    assert report["comparison"].paper.overall.n == selected.sum() == 720
    assert report["comparison"].paper.overall.rms == pytest.approx(rms, rel=1e-9)
    assert f"| 720 | {rms:.4f} |" in table
    # And the samples it is evaluated on are the lattice's analytic state: in the interior
    # of the dry run sheared at 2/s, mu_T = SHEAR / PRESSURE and G_T = 2 I / sqrt 3 (I_v = 0)
    # with I = gamma_dot d / sqrt(P / rho_s). Measured: G_T to 2.1e-4 (kernel quadrature),
    # mu_T to 3e-16 (a ratio of two sums with the same kernel weights).
    x, y = position[:, 0], position[:, 1]
    margin = 0.016
    inner = ((run == 0) & (x > margin) & (x < NX * 2 * RADIUS - margin) & (y > margin)
             & (y < NY * 2 * RADIUS - margin))
    assert inner.sum() > 0
    i_exact = 2.0 * 2 * RADIUS / math.sqrt(PRESSURE / DENSITY)
    np.testing.assert_allclose(g_total[inner], 2 * i_exact / math.sqrt(3), rtol=2e-3)
    np.testing.assert_allclose(mu_total[inner], SHEAR / PRESSURE, rtol=1e-12)


def test_missing_corrupt_or_incomplete_files_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(ConfigError, match="not found"):
        analysis.analyse_run(tmp_path / "nope.h5")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5 at all")
    with pytest.raises(ConfigError, match="not a readable HDF5"):
        analysis.analyse_run(bad)
    incomplete = tmp_path / "incomplete.h5"
    io.write_run(incomplete, config_text="", frames={"position": np.zeros((1, 2, 2))},
                 times=np.zeros(1), extra={"radius": np.ones(2), "mass": np.ones(2)})
    with pytest.raises(ConfigError, match="'frames/velocity' is missing"):
        analysis.analyse_run(incomplete)
    # an immersed run written without its config would read as dry: refused (a 3D paper
    # run was, 2026-12-24)
    no_config = _lattice_file(tmp_path / "no_config.h5", viscosity=0.1)
    with h5py.File(no_config, "a") as fh:
        fh.attrs["config_toml"] = ""
        fh["frames/fluid_velocity"] = np.zeros((N_FRAMES, 2, 4, 4), np.float32)
    with pytest.raises(ConfigError, match="without its config_toml"):
        analysis.analyse_run(no_config)
    assert cli.main(["analyse", str(tmp_path / "nope.h5"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "results file not found" in err


@pytest.mark.parametrize("dim", [2, 3])
def test_basal_pore_pressure_averages_the_floor_rows_under_the_back_half(tmp_path, dim):
    """p = 10 Pa x/m + 1000 Pa y/m on a 40 x 20 (x 3) interior grid of a 0.4 m tank with a
    0.1 m column: the default region is the 5 nodes x < 0.05 m of the two lowest rows, whose
    mean is 10 Pa * 0.025 m / m + 1000 Pa * 0.01 m / m (node centres), in each frame."""
    shape = (40, 20) + ((3,) if dim == 3 else ())
    dx = 0.4 / shape[0]
    axes = np.meshgrid(*[(np.arange(n) + 0.5) * dx for n in shape], indexing="ij")
    field = 10.0 * axes[0] + 1000.0 * axes[1]
    path = tmp_path / "run.h5"
    with io.atomic_h5(path) as fh:
        fh["frames/fluid_pressure"] = np.stack([field, 2.0 * field]).astype(np.float32)
        fh.attrs["tank"] = np.array([0.4, 0.2] + ([0.03] if dim == 3 else []))
        fh.attrs["column_length"] = 0.1
    with io.open_results(path) as fh:
        basal = analysis.basal_pore_pressure(fh)
    expected = 10.0 * 0.025 + 1000.0 * 0.01
    np.testing.assert_allclose(basal, [expected, 2.0 * expected], rtol=1e-6)
    dry = tmp_path / "dry.h5"
    with io.atomic_h5(dry) as fh:
        fh.attrs["tank"] = np.array([0.4, 0.2])
    with io.open_results(dry) as fh:
        assert analysis.basal_pore_pressure(fh) is None
