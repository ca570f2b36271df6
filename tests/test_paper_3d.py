"""The 3D immersed column (issue 20), reduced: a few hundred spheres, a coarse lattice, a few
hundred steps, built from the same tables as configs/paper_3d_*.toml.

The scene: 163 of the paper's beads (d = 4.9 mm, 1180 kg/m^3, mu_p = 0.34) poured in 3D into
a 3 x 3 cm column 5 d deep (the packing is shipped in tests/data/packings, so no pour runs
here), released in an 8 x 5 x 2.45 cm closed tank of water, D3Q19 TRT + Smagorinsky at 3
cells per diameter, float32. What must hold, as for the 2D scene (tests/test_hard_cases.py):

- the fluid mass is conserved to float32 round-off (sum_i of every collision increment,
  fluid and Noble-Torczynski solid, is zero; half-way bounce-back returns every population);
- energy: the fluid carries no gravity, so the only sources of energy are the grains'
  reduced weight (m - rho_f V) g and the springs of the poured column (poured dry, so
  buoyancy releases ~85 % of their load at t = 0); the kinetic energy of fluid and grains
  plus the elastic energy can never exceed the work of the reduced weight plus the initial
  elastic energy (the rest goes into viscous and contact dissipation). A blowing-up lattice
  or a coupling that creates energy breaks it at once;
- and in a periodic box with no gravity and no walls, fluid plus grains conserve momentum
  (grains in contact, with initial velocities: PSM moves exactly the momentum the fluid
  loses into the grains, and contact forces are pairwise).
"""

import shutil
import tomllib
from pathlib import Path

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.config import Document
from granjax.coupling.coupled import (
    CoupledParams,
    CouplingStatic,
    fluid_momentum,
    make_coupled,
    unit_factors,
)
from granjax.dem.model import DEMParams, DEMStatic, make_dem
from granjax.dem.packing import load_packing
from granjax.lbm.collision import CollisionModel
from granjax.lbm.lattice import D3Q19
from granjax.lbm.solver import FluidStatic, fluid_params, populations, total_mass
from granjax.models.collapse import build_scene, read_collapse_config
from granjax.models.immersed import build_immersed, read_fluid_config
from granjax.output import io
from granjax.run.scan import scan_steps
from tests.scenes import collapse_toml

PACKINGS = Path(__file__).parent / "data" / "packings"
PACKING = PACKINGS / "packing-3d-L3cm-H3cm-seed0-045d88896236d4c7.h5"
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def reduced_toml(cache) -> str:
    """The reduced column: tests/scenes.py's collapse in 3D, the shipped packing's geometry."""
    return collapse_toml("immersed_collapse", cache, name="reduced_3d",
                         tank=(0.08, 0.05, 0.0245), column_length=0.03, column_height=0.03,
                         packing_seed=0, wall_friction=0.34) + """[fluid]
viscosity = 1.0e-3
cells_per_diameter = 3
les = true
"""


STEPS = 120          # lattice steps: 0.047 s, the column's foot has begun to move


@pytest.fixture(scope="module")
def reduced(tmp_path_factory):
    """(ImmersedScene, DEM scene, states every 40 steps) of the reduced 3D column."""
    cache = tmp_path_factory.mktemp("packings")
    shutil.copy(PACKING, cache)
    doc = Document(tomllib.loads(reduced_toml(cache)), "reduced_3d")
    cfg, params = read_collapse_config(doc)
    scene = build_scene(cfg, params)
    assert scene.packing.spec.key() in PACKING.name, "the shipped packing was not used"
    imm = build_immersed(scene, read_fluid_config(doc))
    run = jax.jit(lambda s: scan_steps(imm.step, imm.params, s, 40))
    states = [imm.state]
    for _ in range(STEPS // 40):
        states.append(run(states[-1]))
    return imm, scene, states


def test_paper_configs_share_the_tank_beads_and_packings():
    """The five configs/paper_3d_*.toml describe one experiment: the seed paper's tank and
    beads, no 2D stand-ins, and the fluids the issue names (dry, 1, 0.2, 0.01, 0.001
    g/(cm s) = 0.1, 0.02, 1e-3, 1e-4 Pa s)."""
    viscosities = {}
    for path in sorted(CONFIGS.glob("paper_3d_*.toml")):
        data = tomllib.loads(path.read_text())
        assert data["scene"]["dimension"] == 3
        assert (data["tank"]["length"], data["tank"]["height"], data["tank"]["depth"]) == (
            0.38, 0.20, 0.065)
        assert (data["column"]["length"], data["column"]["height"]) == (0.06, 0.103)
        assert data["particles"]["radius"] == 2.45e-3
        assert data["particles"]["density"] == 1180.0
        assert data["contact"]["friction"] == 0.34
        assert "rolling_friction" not in data["contact"]
        assert "hydrodynamic_radius_ratio" not in data.get("fluid", {})
        viscosities[path.stem] = data.get("fluid", {}).get("viscosity")
    assert viscosities == {"paper_3d_dry": None, "paper_3d_eta_1": 0.1,
                           "paper_3d_eta_0.2": 0.02, "paper_3d_water": 1e-3,
                           "paper_3d_eta_0.001": 1e-4}


def test_reduced_3d_column_conserves_fluid_mass(reduced):
    """Measured: the float32 fluid mass moves by 8.4e-12 of itself over 120 steps (the
    zero-centred populations' rounding, accumulated in float64); a population lost at one
    node per step would show as ~1e-6. Bound 1e-10."""
    imm, _, states = reduced
    mass = [float(total_mass(s.fluid, imm.fluid_static)) for s in states]
    drift = max(abs(m - mass[0]) for m in mass) / mass[0]
    print(f"3D fluid mass drift over {STEPS} float32 steps: {drift:.2e}")
    assert states[-1].fluid.f.dtype == np.float32
    assert drift < 1e-10


def test_reduced_3d_column_collapses_within_the_energy_budget(reduced):
    """At every recorded instant: kinetic energy of fluid + grains + elastic energy <= the
    work of the reduced weight + the initial elastic energy (measured 0.43-0.45 of it over
    120 steps), and the collapse has started (the column's foot moved by more than a tenth
    of a grain radius; measured 0.40 r)."""
    from granjax.dem.model import make_energy

    imm, scene, states = reduced
    energy = jax.jit(make_energy(imm.dem_static))
    elastic0 = float(energy(imm.params.dem, states[0].dem)["elastic"])
    dx, units = imm.coupling.dx, imm.units
    rho_f = float(imm.params.fluid_density)
    g = -float(np.asarray(scene.params.gravity)[1])
    start = np.asarray(states[0].dem.position, float)
    mass = np.asarray(states[0].dem.mass, float)
    volume = 4.0 / 3.0 * np.pi * np.asarray(states[0].dem.radius, float) ** 3
    reduced_weight = (mass - rho_f * volume) * g
    lattice = imm.fluid_static.lattice
    c = jnp.asarray(lattice.c, jnp.float64)
    fluid = ~np.asarray(imm.fluid_static.solid)
    ratios = []
    for s in states[1:]:
        f = populations(imm.fluid_static, s.fluid).astype(jnp.float64)
        rho = jnp.sum(f, axis=0)
        u = jnp.einsum("q...,qd->d...", f, c) / rho
        ke_lu = 0.5 * jnp.sum(jnp.where(fluid, rho * jnp.sum(u**2, axis=0), 0.0))
        ke_fluid = float(ke_lu) * rho_f * dx**3 * (dx / units.dt) ** 2
        v = np.asarray(s.dem.velocity, float)
        w = np.asarray(s.dem.angular_velocity, float)
        inertia = np.asarray(s.dem.inertia, float)
        ke_grains = 0.5 * np.sum(mass * np.sum(v**2, -1)) + 0.5 * np.sum(
            inertia * np.sum(w**2, -1))
        work = float(np.sum(reduced_weight * (start[:, 1] - np.asarray(s.dem.position[:, 1]))))
        held = ke_fluid + ke_grains + float(energy(imm.params.dem, s.dem)["elastic"])
        ratios.append(held / (work + elastic0))
        assert np.all(np.isfinite(np.asarray(s.fluid.f)))
        assert 0.0 < held <= work + elastic0
    foot = np.max(np.asarray(states[-1].dem.position[:, 0]) - start[:, 0])
    print("energy held / (work + initial elastic):", [f"{r:.3f}" for r in ratios],
          f"work {work:.3e} J, initial elastic {elastic0:.3e} J; foot moved "
          f"{foot / float(np.mean(states[0].dem.radius)):.2f} r")
    assert foot > 0.1 * float(np.mean(states[0].dem.radius))


def test_3d_grains_and_fluid_conserve_momentum_in_a_periodic_box():
    """27 touching spheres of the shipped packing, initial velocities, no gravity, a periodic
    D3Q19 box with no walls, a 1 Pa s fluid (the grains relax in ~2 ms, 25 steps), soft
    contacts (t_c = 90 steps), float64: p_fluid + sum m v + sum F dt / 2 (velocity Verlet
    owes each grain half its last force) is constant. Measured: 1.2e-15 of the grains'
    initial momentum over 150 steps (mean speed down to 5 % of the initial). Bound 1e-12."""
    packing = load_packing(PACKING)
    order = np.argsort(np.linalg.norm(packing.position - packing.position.mean(0), axis=1))
    pick = order[:27]
    radius = packing.radius[pick]
    dx = 2.45e-3 / 3
    centre = packing.position[pick] - packing.position[pick].mean(0)
    cells = (32, 32, 32)
    box = tuple(n * dx for n in cells)
    position = centre + 0.5 * np.asarray(box)
    nu, tau = 1e-3, 0.8
    nu_lu = (tau - 0.5) / 3.0
    dt = nu_lu * dx * dx / nu
    fs = FluidStatic(lattice=D3Q19, shape=cells, collision=CollisionModel("trt"),
                     dtype="float64", forced=False)
    ds = DEMStatic(dim=3, box=box, dt=dt, max_radius=float(radius.max()), walls=(),
                   dtype="float64")
    dp = DEMParams.create(3, normal_stiffness=20.0, restitution=0.6, friction=0.34,
                          gravity=(0.0, 0.0, 0.0))
    cs = CouplingStatic(dx=dx, dt=dt, substeps=1, hydrodynamic_radius_ratio=1.0,
                        max_radius=float(radius.max()), wall_layers=(0, 0, 0))
    rng = np.random.default_rng(0)
    v0 = 2e-3 * rng.normal(size=(27, 3))
    dem0 = make_dem(ds)[0](dp, jnp.asarray(position), jnp.asarray(radius), 1180.0,
                           velocity=jnp.asarray(v0))
    params = CoupledParams(fluid=fluid_params(fs, viscosity=nu_lu), dem=dp,
                           fluid_density=jnp.asarray(1000.0))
    init, step = make_coupled(fs, ds, cs)
    state = init(params, dem0)
    force_unit, _ = unit_factors(cs, ds, params.fluid_density)
    momentum_unit = force_unit * cs.dt

    def total(s):
        grains = jnp.sum(s.dem.mass[:, None] * s.dem.velocity + 0.5 * s.dem.force * cs.dt, 0)
        return np.asarray(fluid_momentum(fs, s) * momentum_unit + grains)

    p0 = total(state)
    state = jax.jit(lambda s: scan_steps(step, params, s, 150))(state)
    p1 = total(state)
    scale = float(np.sum(np.asarray(dem0.mass)[:, None] * np.abs(v0)))
    speed = np.linalg.norm(np.asarray(state.dem.velocity), axis=1)
    print(f"momentum change / grains' momentum: {np.max(np.abs(p1 - p0)) / scale:.2e}; "
          f"mean speed {np.mean(speed) / np.mean(np.linalg.norm(v0, axis=1)):.3f} of v0")
    assert np.mean(speed) < 0.5 * np.mean(np.linalg.norm(v0, axis=1))   # drag acted
    np.testing.assert_allclose(p1, p0, atol=1e-12 * scale)


@pytest.mark.slow
def test_sphere_settling_in_a_closed_box_against_ten_cate_2002(tmp_path):
    """ten Cate et al. (2002), case E1 (Re = 1.5, St = 0.19): a nylon sphere (d = 15 mm,
    1120 kg/m^3) released from rest with its bottom 8 d above the floor of a closed
    100 x 100 x 160 mm box of silicon oil (970 kg/m^3, 0.373 Pa s); its measured peak
    velocity is 0.947 u_inf = 0.0363 m/s +- 1 % (experiments/data/ten_cate2002_settling.csv:
    Table I's u_inf, Table II's measured ratio). The `settling` model at 6 cells per diameter,
    TRT tau = 0.8, float32, through the user's path (build_model, simulate.run).

    Measured: peak 0.03837 m/s (+5.7 %) at t = 1.71 s, 6 cells per diameter; 0.03669 m/s
    (+1.1 %) at 8 (experiments/paper_3d.md): PSM's sphere is slightly smaller than its
    geometric radius on a coarse lattice, so it falls faster (as in
    tests/test_settling_model.py). Bound 10 %, and the peak must come before the sphere
    nears the floor (ten Cate's Fig. 8: the deceleration starts about 1.5 d above it)."""
    from granjax.models import build_model
    from granjax.models.settling import step_velocities
    from granjax.run import simulate

    data_file = Path(__file__).resolve().parents[1] / "experiments" / "data" / \
        "ten_cate2002_settling.csv"
    rows = io.read_csv(data_file, text=("case", "tag"))
    case = next(r for r in rows if r["case"] == "E1")
    d = case["diameter_m"]
    doc = {
        "scene": {"kind": "settling", "name": "ten_cate_e1", "dimension": 3,
                  "dtype": "float32"},
        "box": {"length": 0.100, "height": 0.160, "depth": 0.100, "periodic": False},
        "particles": {"radius": 0.5 * d, "density": case["particle_density"],
                      "positions": [[0.05, case["release_height_m"], 0.05]]},
        "fluid": {"viscosity": case["viscosity_pa_s"],
                  "density": case["fluid_density"], "cells_per_diameter": 6,
                  "tau": 0.8, "collision": "trt"},
        "contact": {"normal_stiffness": 2000.0, "restitution": 0.5, "friction": 0.3,
                    "gravity": 9.81},
        "run": {"duration": 2.6, "frames": 20},
    }
    sim, settings = build_model(Document(doc, "ten_cate_e1"))
    path = simulate.run(sim, tmp_path, progress=False, make_plots=False,
                        checkpoint_every=1000)
    with h5py.File(path, "r") as fh:
        frames = {k: fh["frames"][k][()] for k in fh["frames"]}
    v = -step_velocities(frames)[:, 0, 1]
    peak = int(np.argmax(v))
    height = frames["position"][:, 0, 1]
    measured = case["peak_velocity_m_s"]
    print(f"peak {v[peak]:.5f} m/s at t = {peak * sim.time_step:.3f} s; measured {measured}; "
          f"error {v[peak] / measured - 1:+.3f}")
    assert abs(v[peak] / measured - 1) < 0.10
    assert peak < len(v) - 1 and v[-1] < v[peak]           # a peak, not still accelerating
    assert height.min() > 0.5 * d                           # stayed above the floor


def test_3d_fluid_snapshot_draws_the_mid_depth_plane(tmp_path):
    """`granjax run` of a 3D immersed scene ends with the fluid snapshot (collapse_plots):
    it took a 2D frame's (2, nx, ny) velocity and failed on a 3D (3, nx, ny, nz) one after
    the whole run (found on a 0.1 Pa s paper run, 2026-12-24). Now the node plane nearest
    mid-depth is drawn: its in-plane velocity and pressure, and the spheres it cuts as discs
    of radius sqrt(r^2 - dz^2); a sphere clear of the plane is left out."""
    from granjax.plots.immersed import fluid_snapshot, mid_depth_section

    tank = np.array([0.04, 0.03, 0.02])
    nx, ny, nz = 20, 15, 10                       # dx = 2 mm; mid plane k = 5, z = 11 mm
    rng = np.random.default_rng(0)
    u = rng.standard_normal((2, 3, nx, ny, nz)).astype(np.float32) * 0.01
    p = rng.standard_normal((2, nx, ny, nz)).astype(np.float32)
    position = np.array([[0.01, 0.01, 0.011], [0.02, 0.01, 0.012], [0.03, 0.01, 0.002]])
    radius = np.array([0.002, 0.002, 0.002])
    path = tmp_path / "fake_3d.h5"
    with h5py.File(path, "w") as fh:
        fh["time"] = np.array([0.0, 0.3])
        fh["radius"] = radius
        fh["frames/fluid_velocity"] = u
        fh["frames/fluid_pressure_mean"] = p
        fh["frames/position"] = np.stack([position, position])
        fh.attrs["tank"] = tank
    cut_u, cut_p, centres, section, z = mid_depth_section(u[1], p[1], position, radius, tank)
    assert z == pytest.approx(0.011)
    assert cut_u.shape == (2, nx, ny) and cut_p.shape == (nx, ny)
    np.testing.assert_array_equal(cut_u, u[1, :2, :, :, 5])
    np.testing.assert_allclose(section, [0.002, np.sqrt(0.002 ** 2 - 0.001 ** 2)])
    np.testing.assert_array_equal(centres, position[:2, :2])
    png = fluid_snapshot(path, tmp_path)
    assert png is not None and png.stat().st_size > 10_000
