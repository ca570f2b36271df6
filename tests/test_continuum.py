"""The continuum collapse model (granjax.continuum): exact solutions, gradients, a twin fit.

Solver checks against exact solutions (float64): a column at rest carries the weight of the
material above it; a rigid-plastic block on a Coulomb incline sticks for tan(theta) < mu and
slides with g (sin theta - mu cos theta) otherwise; the transfers conserve mass; the return
map's plastic rate solves the law it is given.
"""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.continuum import (
    Column,
    ContinuumParams,
    Fluid,
    InertialLaw,
    Material,
    MPMStatic,
    TransientLaw,
    ViscousLaw,
    collapse_setup,
    make_forward,
    make_mpm,
    stable_time_step,
)
from granjax.continuum.fit import batched, make_case_batch
from granjax.continuum.mpm import grid_mass_total, kinetic_energy

DX = 0.004
DT = stable_time_step(DX, 2.0e5, 0.3, 0.6 * 1180.0)


def _run(static, params, n, record=None):
    init, step = make_mpm(static)

    def body(s, _):
        s = step(params, s)
        return s, (record(s) if record else None)

    return jax.jit(lambda s: jax.lax.scan(body, s, None, length=n))(init(params))


def test_column_at_rest_carries_lithostatic_vertical_stress():
    """A column settled from zero stress in a frictionless box (dynamic relaxation, 3000
    steps, KE 3e-11 J/m) carries sigma_yy = g x (mass above) per width. Averaged over each
    cell's two rows of points (MPM's stress alternates row to row within a cell), measured:
    0.1-0.5 % in the interior cells, -1.6 % in the second cell above the floor, -1.8 % in
    the top cell (the free surface); asserted 2 % on all of them. The first cell, whose
    points' supports reach the floor's boundary nodes, is 10 % high (a known MPM boundary
    layer) and is not asserted."""
    static = MPMStatic(cells=(5, 14), cell_size=DX, time_step=DT, column_cells=(5, 12),
                       damping=50.0, initial_stress="zero", dtype="float64")
    params = ContinuumParams(column=Column(length=5 * DX, height=12 * DX),
                             material=Material(wall_friction=0.0))
    state, _ = _run(static, params, 3000)
    ny = 24
    syy = -np.asarray(state.stress[:, 1, 1]).reshape(-1, ny)
    mass = np.asarray(state.mass).reshape(-1, ny)
    above = np.cumsum(mass[:, ::-1], axis=1)[:, ::-1] - 0.5 * mass
    overburden = 9.81 * above / static.particle_spacing
    cell_stress = syy.mean(0).reshape(-1, 2).mean(1)
    cell_overburden = overburden.mean(0).reshape(-1, 2).mean(1)
    error = np.abs(cell_stress / cell_overburden - 1)[1:]
    assert error.max() < 0.02, error
    assert float(kinetic_energy(state)) < 1e-6


@pytest.mark.parametrize("tan_theta", [0.3, 0.6])
def test_block_on_incline_sticks_or_slides_with_coulomb_acceleration(tan_theta):
    """A block with internal friction 2 (it cannot yield) on a floor of friction mu = 0.4,
    gravity tilted by theta: for tan(theta) = 0.3 < mu it stays (measured drift 1.3e-5 m,
    speed 1.1e-5 m/s: the elastic settling); for 0.6 > mu its centre of mass accelerates at
    g (sin theta - mu cos theta) (linear fit after 30 ms: measured relative error 1.4e-5,
    asserted 2e-4)."""
    mu = 0.4
    theta = float(np.arctan(tan_theta))
    static = MPMStatic(cells=(60, 10), cell_size=DX, time_step=DT, column_cells=(6, 3),
                       dtype="float64")
    params = ContinuumParams(law=InertialLaw(mu_s=2.0, mu_2=2.0),
                             column=Column(length=6 * DX, height=3 * DX, slope=theta),
                             material=Material(floor_friction=mu, wall_friction=0.0))

    def centre(s):
        m = s.mass / jnp.sum(s.mass)
        return jnp.sum(m * s.velocity[:, 0]), jnp.sum(m * s.position[:, 0])

    n = 1200
    _, (v, x) = _run(static, params, n, centre)
    v, x = np.asarray(v), np.asarray(x)
    t = np.arange(1, n + 1) * DT
    expected = 9.81 * (np.sin(theta) - mu * np.cos(theta))
    if expected < 0:
        assert abs(x[-1] - x[0]) < 1e-4 and abs(v[-1]) < 1e-4
    else:
        late = t > 0.03
        slope = np.polyfit(t[late], v[late], 1)[0]
        assert abs(slope / expected - 1) < 2e-4, (slope, expected)


def test_collapse_conserves_mass_to_round_off():
    """Material points carry fixed masses; the check is that the particle-to-grid transfer
    puts all of it on the grid (B-spline partition of unity, every support node inside the
    grid) after the column has spread to the floor and the wall: measured 2e-16 relative
    in float64, asserted 1e-13."""
    setup = collapse_setup(max_length=0.04, max_height=0.08, tank_length=0.12, duration=0.1,
                           cells_across=4, frames=2, dtype="float64")
    params = ContinuumParams(column=Column(length=0.04, height=0.08))
    deposit = jax.jit(make_forward(setup))(params)
    state = deposit.state
    total = float(jnp.sum(state.mass))
    bulk = 0.6 * 1180.0 * 0.04 * 0.08
    assert abs(total / bulk - 1) < 1e-13
    assert abs(float(grid_mass_total(setup.mpm, state)) / total - 1) < 1e-13
    assert float(deposit.observables.runout) > 0.05   # it spread (measured 0.058 m from 0.04)


@pytest.mark.parametrize("law", [TransientLaw(), InertialLaw(), ViscousLaw()],
                         ids=["mu_T(G_T)", "mu(I)", "mu(I_v)"])
def test_return_map_rate_solves_the_law(law):
    """The plastic rate x of the return map satisfies tau - a x = mu(x) P for the law
    (closed form for the saturating laws, Newton for mu(I_v)), over five decades of
    pressure and overstress: measured residual below 1e-12 of tau (float64), asserted
    1e-10."""
    from granjax.continuum.mpm import lame_constants, stress_update

    rng = np.random.default_rng(0)
    n = 200
    p = jnp.asarray(10 ** rng.uniform(-1, 4, n))
    over = jnp.asarray(rng.uniform(1.05, 3.0, n))
    material = Material()
    fluid = Fluid(viscosity=1e-2, density=1000.0)
    a = DT * lame_constants(material)[1]
    tau = over * law.friction(jnp.zeros_like(p), p, material, fluid) * p
    # a pure-shear trial stress with pressure p and shear tau
    stress = jnp.zeros((n, 2, 2)).at[:, 0, 0].set(-p).at[:, 1, 1].set(-p)
    stress = stress.at[:, 0, 1].set(tau).at[:, 1, 0].set(tau)
    update = jax.jit(lambda s: stress_update(law, material, fluid, s, jnp.zeros((n, 2, 2)),
                                             DT, 30))
    new, rate = update(stress)
    new_tau = new[:, 0, 1]
    assert np.all(np.asarray(rate) > 0)
    np.testing.assert_allclose(new_tau, tau - a * rate, rtol=1e-12)
    residual = new_tau - law.friction(rate, p, material, fluid) * p
    assert np.max(np.abs(residual) / np.asarray(tau)) < 1e-10


def test_return_map_gradient_is_the_implicit_derivative():
    """d(new shear stress)/d(mu_c, mu_F, G_0, trial shear) through the return map against
    central differences (h = 1e-6 relative, float64): closed form for mu_T(G_T), Newton plus
    one differentiable step for mu(I_v) (its constants mu_1, mu_2, I_0). Measured relative
    error 3.2e-9 (mu_T) and 4.2e-10 (mu(I_v)), the differences' round-off; asserted 3e-8."""
    from granjax.continuum.mpm import stress_update

    p = jnp.asarray([20.0, 300.0, 4000.0])
    material, fluid = Material(), Fluid(viscosity=1e-2, density=1000.0)
    n = p.shape[0]

    def new_shear(theta, law_cls):
        law = law_cls(*theta[:3])
        tau = theta[3] * p
        stress = jnp.zeros((n, 2, 2)).at[:, 0, 0].set(-p).at[:, 1, 1].set(-p)
        stress = stress.at[:, 0, 1].set(tau).at[:, 1, 0].set(tau)
        return stress_update(law, material, fluid, stress, jnp.zeros((n, 2, 2)), DT, 40)[0][
            :, 0, 1]

    for law_cls, theta in [(TransientLaw, [0.34, 0.7, 0.054, 0.9]),
                           (ViscousLaw, [0.32, 0.7, 0.005, 0.9])]:
        theta = jnp.asarray(theta)
        value = jax.jit(lambda t, c=law_cls: new_shear(t, c))
        jac = np.asarray(jax.jit(jax.jacrev(value))(theta))
        steps = 1e-6 * np.asarray(theta)[:, None] * np.eye(4)
        fd = np.stack([(np.asarray(value(theta + h)) - np.asarray(value(theta - h))) / (2 * h[k])
                       for k, h in enumerate(steps)], axis=1)
        error = np.max(np.abs(jac - fd) / np.abs(fd).max(axis=0))
        assert error < 3e-8, (law_cls, error)


def test_forward_vmaps_over_aspect_ratios_and_fluids():
    """One vmapped call over (column, fluid) cases gives each case's own unbatched run
    (the inactive points of the shared lattice never count): measured difference 0 to
    round-off (float64), asserted 1e-12 relative; and the cases differ (H_f by 3.0 cm)."""
    from granjax.continuum.fit import batched, make_case_batch

    setup = collapse_setup(max_length=0.03, max_height=0.06, tank_length=0.09,
                           duration=0.01, cells_across=3, frames=2, dtype="float64")
    simulate = make_forward(setup)
    columns = [Column(0.03, 0.03), Column(0.03, 0.06)]
    fluids = [Fluid(0.0, 0.0), Fluid(0.1, 1000.0)]
    cases = make_case_batch(ContinuumParams(), columns, fluids, "float64")
    together = jax.jit(batched(simulate))(cases).observables
    one = jax.jit(simulate)
    for k, (column, fluid) in enumerate(zip(columns, fluids, strict=True)):
        alone = one(ContinuumParams(column=column, fluid=fluid)).observables
        np.testing.assert_allclose(together.front[k], alone.front, rtol=1e-12)
        np.testing.assert_allclose(together.profile[k], alone.profile, rtol=1e-12, atol=1e-15)
    assert abs(float(together.final_height[1] - together.final_height[0])) > 0.01


@pytest.mark.slow
def test_collapse_gradients_match_central_differences():
    """d(L_f, H_f, h(x = 7.25 cm))/d(mu_c, mu_F, G_0) of a dry A = 2 collapse (L_i = 4 cm,
    4 cells across, 1465 steps, float64), reverse and forward mode, against central
    differences (h = 1e-3 relative): measured relative error 0.31 % at worst (H_f on mu_F);
    asserted 2 % (the issue's bound). About a minute, mostly compilation."""
    L = 0.04
    setup = collapse_setup(max_length=L, max_height=2 * L, tank_length=0.16, duration=0.3,
                           cells_across=4, frames=5, profile_points=32, dtype="float64")
    simulate = make_forward(setup)
    base = ContinuumParams(column=Column(length=L, height=2 * L))
    point = int(np.argmin(np.abs(setup.profile_grid - 0.0725)))

    def observe(theta):
        obs = simulate(dataclasses.replace(base, law=TransientLaw(*theta))).observables
        return jnp.stack([obs.runout, obs.final_height, obs.profile[point]])

    theta = jnp.asarray([0.34, 0.7, 0.054])
    reverse = np.asarray(jax.jit(jax.jacrev(observe))(theta))
    forward = np.asarray(jax.jit(jax.jacfwd(observe))(theta))
    value = jax.jit(observe)
    fd = np.zeros((3, 3))
    for k in range(3):
        h = 1e-3 * float(theta[k])
        e = jnp.zeros(3).at[k].set(h)
        fd[:, k] = (np.asarray(value(theta + e)) - np.asarray(value(theta - e))) / (2 * h)
    np.testing.assert_allclose(reverse, fd, rtol=0.02)
    np.testing.assert_allclose(forward, fd, rtol=0.02)


@pytest.mark.slow
def test_twin_fit_recovers_transient_law_constants():
    """Twin: deposits (runouts and 24-point profiles) of A = 1, 2, 3 columns (L_i = 4 cm) in
    water (1e-3 Pa s) and in a 1 Pa s fluid, made with (mu_c, mu_F, G_0) = (0.34, 0.7,
    0.054), fitted with optax L-BFGS from (0.51, 1.05, 0.081), 50 % off each. Measured:
    inside 5 % from iteration 16, and after 25 iterations (0.340002, 0.700000, 0.054001),
    errors 5e-6, 0, 1e-5 (float32 round-off); asserted 5 % (the issue's bound), which 25
    iterations pass with room. 4 cells across, 2270 steps per collapse, the six collapses
    one vmap, a forward-mode gradient (figures from a standalone run of the same fit);
    7-11 minutes under pytest on 2 shared cores (401 s and 664 s measured)."""
    from granjax.continuum.fit import (
        DepositData,
        batched,
        fit_law,
        make_case_batch,
        make_deposit_loss,
    )

    L = 0.04
    material = Material(youngs_modulus=3.0e4)
    setup = collapse_setup(max_length=L, max_height=3 * L, tank_length=0.24, duration=1.2,
                           cells_across=4, frames=10, material=material, profile_points=24)
    simulate = make_forward(setup)
    fluids = [Fluid(1e-3, 1000.0), Fluid(1.0, 1000.0)]
    aspects = [1.0, 2.0, 3.0]
    cases = make_case_batch(ContinuumParams(material=material),
                            [Column(L, a * L) for _ in fluids for a in aspects],
                            [f for f in fluids for _ in aspects])
    truth = jax.jit(batched(simulate))(cases).observables
    data = DepositData(runout=truth.runout, runout_sigma=0.01 * L, profile=truth.profile,
                       profile_sigma=0.01 * L)
    residuals, loss = make_deposit_loss(simulate, cases, data,
                                        lambda t: TransientLaw(t[0], t[1], t[2]))
    fit = fit_law(residuals, loss, [0.51, 1.05, 0.081], iterations=25)
    error = fit.constants / np.array([0.34, 0.7, 0.054]) - 1
    assert np.all(np.abs(error) < 0.05), (fit.constants, error)


@pytest.mark.parametrize(("field", "kwargs"), [
    ("max_length", {"max_length": 0.0}),
    ("tank_length", {"tank_length": 0.01}),
    ("duration", {"duration": -1.0}),
    ("cells_across", {"cells_across": 1}),
    ("courant", {"courant": 1.5}),
    ("dtype", {"dtype": "float16"}),
])
def test_bad_setup_is_one_line_naming_the_field(field, kwargs):
    """Bad sizes are refused before any compute with a one-line ConfigError naming the field
    and its allowed range."""
    from granjax.config import ConfigError

    args = {"max_length": 0.04, "max_height": 0.08, "tank_length": 0.2, "duration": 0.1}
    args.update(kwargs)
    with pytest.raises(ConfigError, match=rf"^{field} = .* is out of range: must ") as info:
        collapse_setup(**args)
    assert "\n" not in str(info.value)


def test_bad_checkpoint_choice_is_refused():
    """An unknown checkpointing choice or a segment that does not divide a frame is refused."""
    from granjax.config import ConfigError

    setup = collapse_setup(max_length=0.04, max_height=0.04, tank_length=0.1, duration=0.01,
                           cells_across=3, frames=1)
    with pytest.raises(ConfigError, match="^checkpoint = 'all' is out of range"):
        make_forward(setup, checkpoint="all")
    with pytest.raises(ConfigError, match="^segment = .* must divide steps_per_frame"):
        make_forward(setup, segment=setup.steps_per_frame + 1)


# slow since the CLI run of tests/test_continuum_cli.py joined the default suite (10.8 s
# against its 15.7 s, one pytest run each at load average ~10)
@pytest.mark.slow
def test_newton_and_closed_form_return_maps_give_the_same_collapse():
    """mu(I_v) with eta_f = 0 is the constant mu_1, and so is mu(I) with mu_s = mu_2: a short
    collapse (49 steps, float64) with each, the first through the Newton return map and
    the second through the closed form, ends in the same state. Measured position
    difference 0 m (both roots are exact for a constant friction; the default mu_T law
    moves the points by 1.5e-5 m in the same time, so the check can fail); asserted
    1e-12 m."""
    setup = collapse_setup(max_length=0.03, max_height=0.06, tank_length=0.09,
                           duration=0.01, cells_across=3, frames=1, dtype="float64")
    simulate = jax.jit(make_forward(setup))
    column = Column(0.03, 0.06)
    newton = simulate(ContinuumParams(law=ViscousLaw(mu_1=0.45, mu_2=0.45), column=column))
    closed = simulate(ContinuumParams(law=InertialLaw(mu_s=0.45, mu_2=0.45), column=column))
    assert float(jnp.max(newton.state.plastic_rate)) > 0   # it yielded
    np.testing.assert_allclose(newton.state.position, closed.state.position, rtol=0,
                               atol=1e-12)


@pytest.mark.slow
def test_deposit_front_converges_with_the_grid_and_the_farthest_point_does_not():
    """The dry a = 1 column (L_i = 4 cm; mu_T(G_T) fitted to the collapse DEM's own fields,
    experiments/continuum_closure_fields.json) at 20 and 30 cells across L_i: the front
    where the deposit is half a grain thick (`deposit_front`, what a grain deposit's runout
    is) moves by 3.1 % (1.081 -> 1.048 in (L_f - L_i) / L_i; bound 6 %), while the farthest
    material point runs 13 % farther (1.477 -> 1.675; asserted > 6 %): a film thinner than
    a grain creeps ahead as the grid is refined, so `runout` is not a grain deposit's
    runout and is not what a DEM is compared with (experiments/continuum_dem_ensemble.md).
    Replaces the 15 % check against the DEM at 10 cells, which passed only through the
    coarse grid and a single packing per a (docs/continuum.md)."""
    mu_c, mu_f, g_0 = json.loads((Path(__file__).resolve().parents[1] / "experiments"
                                  / "continuum_closure_fields.json").read_text()
                                 )["dry"]["constants"]
    length, aspect = 0.04, 0.998
    material = Material(solid_fraction=0.8)
    cases = make_case_batch(ContinuumParams(law=TransientLaw(mu_c, mu_f, g_0),
                                            material=material),
                            [Column(length, aspect * length)], [Fluid()])
    fronts, points = [], []
    for cells in (20, 30):
        setup = collapse_setup(max_length=length, max_height=aspect * length,
                               tank_length=0.3, duration=0.8, cells_across=cells,
                               frames=20, material=material, profile_points=1200)
        obs = jax.jit(batched(make_forward(setup)))(cases).observables
        fronts.append((float(obs.deposit_front[0]) - length) / length)
        points.append((float(obs.runout[0]) - length) / length)
    assert abs(fronts[1] / fronts[0] - 1) < 0.06, fronts
    assert points[1] / points[0] - 1 > 0.06, points


@pytest.mark.slow
def test_dry_collapse_within_15_percent_of_the_size_converged_dem_ensembles():
    """Issue 21's dry check: the continuum (mu_T(G_T) fitted to the collapse DEM's own
    coarse-grained fields, experiments/continuum_closure_fields.json; the floor at the DEM's
    measured basal friction, |F_t| / F_n averaged over every case of
    experiments/continuum_dem_ensemble_dem.csv) against granjax's 2D DEM ensembles (three
    pours each, shipped in that CSV) at L_i / d = 24.5, where the DEM's runout no longer
    depends on L_i / d, for a = 0.5, 1, 1.73 and 3: the deposit front (h >= d/2, what a grain
    deposit's runout is) and H_f within 15 % of the ensemble means at 30 cells across L_i
    (at 20 the thin front of a = 0.5 is not converged: +20 % there,
    experiments/continuum_dem_ensemble.md).
    Measured (2026-12-24, floor 0.223):
    runout +1, -6, -3, -13 %, H_f +2, +1, -3, -2 % at a = 0.5, 1, 1.73, 3."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import continuum_dem_ensemble as ensemble

    cases = ensemble.ensembles(ensemble.read_dem())
    floor = ensemble.floor_frictions(cases)["magnitude"]
    converged = [c for c in cases if c["length"] == 0.12]
    assert [c["a_target"] for c in converged] == [0.5, 1.0, 1.73, 3.0]
    errors = []
    for case in converged:
        row = ensemble.run_continuum(case, 30, floor)
        errors.append((row["runout_half_grain"] / case["runout"] - 1,
                       row["height"] / case["height"] - 1))
    print("(runout, H_f) errors against the DEM means:", errors)
    assert all(abs(r) < 0.15 and abs(h) < 0.15 for r, h in errors), errors
