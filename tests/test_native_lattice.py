"""The compiled lattice step (backend "native", granjax.native.lattice) against the pure-JAX
reference (backend "xla", granjax.lbm.solver and the coupled step's moment-form collision),
forward, reverse and batched.

Reference: the xla step itself, which the rest of the suite validates against analytic flows;
the kernel is written to the same formulas in the same order, so they agree to round-off:
float64 states within 1e-12 relative after 10 steps (measured <= 1.1e-15), and gradients
through a checkpointed scan of 200 steps within 1e-8 (measured <= 4e-13). Both gradients are
also checked against central finite differences. Skipped, with the reason,
where the kernels were not built at install.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax.native as native
from granjax.lbm.collision import CollisionModel, tau_from_viscosity
from granjax.lbm.equilibrium import equilibrium
from granjax.lbm.lattice import D2Q9, D3Q19
from granjax.lbm.moment_form import MomentForm, SolidBlend, collide
from granjax.lbm.moment_form import moments as moments_of
from granjax.lbm.solver import (
    FluidState,
    FluidStatic,
    _total_force,
    fluid_params,
    make_fluid,
    streamed_populations,
)
from granjax.lbm.stream import unstream

try:  # the driver's module is being moved (issue 22)
    from granjax.run.scan import scan_steps
except ImportError:
    from granjax.run.scan import scan_steps

if not native.available():
    pytest.skip(f"compiled kernels unavailable: {native.unavailable_reason()}",
                allow_module_level=True)

from granjax.coupling.coupled import (  # noqa: E402
    CoupledParams,
    CouplingStatic,
    make_coupled,
    tank_lattice,
)
from granjax.coupling.psm import psm_weight  # noqa: E402
from granjax.dem.model import DEMParams, DEMStatic, make_dem  # noqa: E402
from granjax.native.lattice import make_lattice_step, velocity_set_tables  # noqa: E402

GRIDS = {"D2Q9": (D2Q9, (14, 11)), "D3Q19": (D3Q19, (7, 6, 5))}


def wall_masks(shape, walls):
    """Solid on both ends of axis 1 and the low end of axis 0 (a closed and a half-open
    axis); the moving lid is the high axis-1 layer."""
    if walls == "periodic":
        return None, None
    solid = np.zeros(shape, bool)
    solid[:, 0] = solid[:, -1] = True
    solid[0] = True
    moving = None
    if walls == "moving_lid":
        moving = np.zeros(shape, bool)
        moving[:, -1] = True
    return solid, moving


def initial_state(lattice, shape, dtype, seed=0):
    """A disturbed flow: the equilibrium of a random density and velocity plus noise."""
    rng = np.random.default_rng(seed)
    rho = 1.0 + 0.01 * rng.standard_normal(shape)
    u = 0.03 * rng.standard_normal((lattice.d, *shape))
    feq = np.asarray(equilibrium(lattice, jnp.asarray(rho), jnp.asarray(u), zero_centred=True))
    f = feq + 1e-3 * rng.standard_normal(feq.shape)
    return jnp.asarray(unstream(lattice, jnp.asarray(f)), dtype)


def relative(a, b):
    return float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(b)))


def test_compiled_velocity_sets_are_granjax_lattices():
    for lattice in (D2Q9, D3Q19):
        c, w, opp = velocity_set_tables(lattice.q)
        assert np.array_equal(c, lattice.c)
        assert np.array_equal(opp, lattice.opp)
        assert np.allclose(w, lattice.w, rtol=1e-15, atol=0)


def run_both(name, kind, walls, dtype, steps, field_force, les=False):
    lattice, shape = GRIDS[name]
    solid, moving = wall_masks(shape, walls)
    d = lattice.d
    rng = np.random.default_rng(1)
    force = jnp.asarray(1e-4 * rng.standard_normal((d, *shape)), dtype) if field_force else None
    results = {}
    for backend in ("xla", "native"):
        static = FluidStatic(lattice, shape, CollisionModel(kind, les=les), dtype, solid,
                             moving, backend=backend)
        params = fluid_params(static, viscosity=0.04, body_force=[2e-5] + [-1e-5] * (d - 1),
                              wall_velocity=[0.05] + [0.02] * (d - 1), magic=0.21,
                              smagorinsky_constant=0.3)
        _, step = make_fluid(static)
        run = jax.jit(lambda p, f, step=step: jax.lax.scan(
            lambda s, _: (step(p, s, force), None), FluidState(f=f), None, length=steps)[0].f)
        results[backend] = run(params, initial_state(lattice, shape, dtype))
    return results["native"], results["xla"]


@pytest.mark.parametrize("walls", ("periodic", pytest.param("walls", marks=pytest.mark.slow),
                                   "moving_lid"))
@pytest.mark.parametrize("kind", ("bgk", "trt"))
@pytest.mark.parametrize("name", tuple(GRIDS))
def test_native_step_equals_xla_float64(name, kind, walls):
    """BGK / TRT, Guo forcing (uniform plus a per-node field), periodic, walled and
    moving-lid boxes: 10 steps agree to 1e-12 relative (measured <= 1.1e-15). The fixed-wall
    boxes are in the slow tier: the default tier's coupled tests run fixed tank walls."""
    out, ref = run_both(name, kind, walls, "float64", 10, field_force=True)
    assert relative(out, ref) < 1e-12


@pytest.mark.parametrize("name", tuple(GRIDS))
def test_native_step_equals_xla_float32(name):
    """float32, TRT with a moving lid and a force field, 10 steps: within 3e-6 relative of
    the max population (measured 2.9e-7 D2Q9, 3.6e-7 D3Q19: float32 ulps of sums taken in
    another order)."""
    out, ref = run_both(name, "trt", "moving_lid", "float32", 10, field_force=True)
    assert out.dtype == jnp.float32
    assert relative(out, ref) < 3e-6


def blend_steps(name, kind, walls, dtype="float64", les=False, moments=False):
    """(native, xla) one-step functions of (f, params) with the Noble-Torczynski blend, the
    xla one built from the coupled step's pieces (granjax.coupling.coupled.fluid_step);
    with `moments` both also return the streamed populations' moments."""
    lattice, shape = GRIDS[name]
    solid, moving = wall_masks(shape, walls)
    static = FluidStatic(lattice, shape, CollisionModel(kind, les=les), dtype, solid, moving)
    form = MomentForm(lattice, static.collision)
    kernel = make_lattice_step(lattice, shape, dtype, kind, solid, moving, field_force=True,
                               blend=True, les=les, moments=moments)

    def fluid(p):
        return fluid_params(static, viscosity=p["viscosity"], body_force=p["body_force"],
                            wall_velocity=p["wall_velocity"], magic=p["magic"],
                            smagorinsky_constant=p["smagorinsky_constant"])

    def xla_step(p, f):
        fp = fluid(p)
        h = streamed_populations(static, fp, FluidState(f=f))
        tau = tau_from_viscosity(lattice, fp.viscosity)
        force = _total_force(static, fp, p["force"], jnp.dtype(dtype))
        blend = SolidBlend(p["solid_velocity"],
                           functools.partial(psm_weight, p["solid_fraction"]))
        out = collide(form, h, tau, fp.smagorinsky_constant, fp.magic, force, solid=blend)
        return (out, moments_of(form, h)) if moments else out

    def native_step(p, f):
        fp = fluid(p)
        return kernel(f, tau_from_viscosity(lattice, fp.viscosity), fp.magic,
                      fp.wall_velocity, fp.body_force, p["force"], p["solid_fraction"],
                      p["solid_velocity"], smagorinsky_constant=fp.smagorinsky_constant)

    rng = np.random.default_rng(2)
    d = lattice.d
    # A smooth solid: fraction 0..1 with pure-fluid and fully solid plateaus, and a rigid
    # rotation's velocity (random fields make the flow so sensitive that 200 steps have no
    # usable finite difference).
    x = np.meshgrid(*[2 * np.pi * (np.arange(n) + 0.5) / n for n in shape], indexing="ij")
    fraction = np.clip(0.5 + 0.8 * np.sin(x[0]) * np.cos(x[1]), 0.0, 1.0)
    rotation = 0.01 * np.stack([-np.sin(x[1]), np.sin(x[0])] + [np.zeros(shape)] * (d - 2))
    params = {
        "viscosity": jnp.asarray(0.04, dtype), "magic": jnp.asarray(0.21, dtype),
        "body_force": jnp.asarray([2e-5] + [-1e-5] * (d - 1), dtype),
        "wall_velocity": jnp.asarray([0.05] + [0.02] * (d - 1), dtype),
        "force": jnp.asarray(1e-4 * rng.standard_normal((d, *shape)), dtype),
        "solid_fraction": jnp.asarray(fraction, dtype),
        "solid_velocity": jnp.asarray(rotation, dtype),
        "smagorinsky_constant": jnp.asarray(0.3 if les else 0.0, dtype),
    }
    return native_step, xla_step, params, initial_state(lattice, shape, dtype)


@pytest.mark.parametrize("walls", ("periodic", "moving_lid"))
@pytest.mark.parametrize("kind", ("bgk", "trt"))
@pytest.mark.parametrize("name", tuple(GRIDS))
def test_native_psm_blend_equals_xla(name, kind, walls):
    """The partially saturated collision (solid fraction 0..1 with pure fluid and fully
    solid nodes, a solid velocity field), its step and its VJP with respect to every input:
    1e-12 relative (measured <= 1.2e-14)."""
    native_step, xla_step, params, f = blend_steps(name, kind, walls)
    out, native_vjp = jax.vjp(native_step, params, f)
    ref, xla_vjp = jax.vjp(xla_step, params, f)
    assert relative(out, ref) < 1e-12
    cotangent = jnp.asarray(np.random.default_rng(3).standard_normal(ref.shape))
    (p_native, f_native), (p_xla, f_xla) = native_vjp(cotangent), xla_vjp(cotangent)
    assert relative(f_native, f_xla) < 1e-12
    for key in params:
        if key == "magic" and kind == "bgk":
            continue
        if key == "wall_velocity" and walls != "moving_lid":
            continue
        if key == "smagorinsky_constant":
            continue
        assert relative(p_native[key], p_xla[key]) < 1e-12, key


STEPS, SEGMENT = 200, 20


def loss_through_scan(step, f0, weights):
    """A weighted sum of the final populations after STEPS steps of nested checkpoints."""
    def loss(p):
        final = scan_steps(lambda params, f: step(params, f), p, f0, STEPS, segment=SEGMENT)
        return jnp.sum(weights * final)
    return loss


def test_gradient_through_checkpointed_scan_native_equals_xla_and_finite_differences():
    """TRT, moving lid, force field and PSM blend on D2Q9, 200 steps in checkpointed segments
    of 20: d/d(viscosity, body force, force field, solid fraction, solid velocity) native
    vs xla within 1e-8 relative (measured <= 4e-13), and the viscosity, body-force and a
    solid-fraction directional derivative against central differences within 1e-7 (measured
    1.8e-9, 2e-11, 1.3e-9 with the steps below)."""
    native_step, xla_step, params, f0 = blend_steps("D2Q9", "trt", "moving_lid")
    weights = jnp.asarray(np.random.default_rng(4).standard_normal(f0.shape))
    native_loss = jax.jit(loss_through_scan(native_step, f0, weights))
    xla_loss = jax.jit(loss_through_scan(xla_step, f0, weights))
    g_native = jax.jit(jax.grad(loss_through_scan(native_step, f0, weights)))(params)
    g_xla = jax.jit(jax.grad(loss_through_scan(xla_step, f0, weights)))(params)
    for key in ("viscosity", "magic", "body_force", "force", "solid_fraction",
                "solid_velocity", "wall_velocity"):
        assert relative(g_native[key], g_xla[key]) < 1e-8, key
    # Inside the solid's ramp only: B > 1 or < 0 outside [0, 1] would be unstable.
    fraction = params["solid_fraction"]
    direction = 4 * fraction * (1 - fraction) * jnp.asarray(
        np.random.default_rng(5).standard_normal(f0.shape[1:]))
    checks = {
        "viscosity": (jnp.asarray(1.0), g_native["viscosity"]),
        "body_force": (jnp.asarray([1.0, 0.0]), g_native["body_force"][0]),
        "solid_fraction": (direction, jnp.sum(direction * g_native["solid_fraction"])),
    }
    steps = {"viscosity": 4e-7, "body_force": 1e-6, "solid_fraction": 1e-5}
    for key, (tangent, derivative) in checks.items():
        h = steps[key]
        plus = dict(params, **{key: params[key] + h * tangent})
        minus = dict(params, **{key: params[key] - h * tangent})
        for loss in (native_loss, xla_loss):
            fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
            assert abs(float(derivative) - fd) <= 1e-7 * abs(fd), (key, float(derivative), fd)


def test_vmap_over_four_viscosities_equals_four_runs():
    """One batched launch per step (vmap of the FFI call) against four separate native runs
    (the same kernel: identical to 1e-14) and the xla backend's vmap (1e-12); the batched
    gradient likewise against the separate ones."""
    lattice, shape = GRIDS["D3Q19"]
    solid, moving = wall_masks(shape, "moving_lid")

    def final_energy(backend):
        static = FluidStatic(lattice, shape, CollisionModel("trt"), "float64", solid, moving,
                             backend=backend)
        init, step = make_fluid(static)

        def loss(viscosity):
            params = fluid_params(static, viscosity=viscosity, body_force=[1e-5, 0.0, 0.0],
                                  wall_velocity=[0.05, 0.0, 0.0])
            state = scan_steps(step, params, init(params), 30, segment=10)
            return jnp.sum(state.f ** 2)
        return loss

    nus = jnp.asarray([0.01, 0.03, 0.1, 0.3], jnp.float64)
    native_loss, xla_loss = final_energy("native"), final_energy("xla")
    batched = jax.jit(jax.vmap(native_loss))(nus)
    separate = jnp.stack([jax.jit(native_loss)(v) for v in nus])
    assert relative(batched, separate) < 1e-14
    assert relative(batched, jax.jit(jax.vmap(xla_loss))(nus)) < 1e-12
    grads = jax.jit(jax.vmap(jax.grad(native_loss)))(nus)
    separate_grads = jnp.stack([jax.jit(jax.grad(native_loss))(v) for v in nus])
    assert relative(grads, separate_grads) < 1e-12


@pytest.mark.parametrize("name, kind", (("D2Q9", "trt"), ("D3Q19", "bgk")))
def test_native_les_step_equals_xla(name, kind):
    """Smagorinsky LES (C_s = 0.3: tau_eff rises up to 1.3 % above tau0 = 0.62 on this
    disturbed state) on BGK and TRT with Guo forcing and a moving lid: 10 float64 steps
    agree to 1e-12 relative (measured <= 8.6e-16)."""
    out, ref = run_both(name, kind, "moving_lid", "float64", 10, field_force=True, les=True)
    assert relative(out, ref) < 1e-12


@pytest.mark.parametrize("name, kind", (("D2Q9", "bgk"), ("D3Q19", "trt")))
def test_native_les_blend_and_moments_vjp_equal_xla(name, kind):
    """LES with the PSM blend and the moments output the coupled step reads (drho, j, Pi):
    the step, the moments and the VJP with respect to every input (C_s included) through
    both outputs agree with jax.vjp of the xla pieces to 1e-12 relative (measured: step and
    moments <= 3.1e-16, VJP <= 2.9e-15)."""
    native_step, xla_step, params, f = blend_steps(name, kind, "moving_lid", les=True,
                                                   moments=True)
    (out, m), native_vjp = jax.vjp(native_step, params, f)
    (ref, m_ref), xla_vjp = jax.vjp(xla_step, params, f)
    assert relative(out, ref) < 1e-12
    assert relative(m, m_ref) < 1e-12
    rng = np.random.default_rng(3)
    cotangent = (jnp.asarray(rng.standard_normal(ref.shape)),
                 jnp.asarray(rng.standard_normal(m_ref.shape)))
    (p_native, f_native), (p_xla, f_xla) = native_vjp(cotangent), xla_vjp(cotangent)
    assert relative(f_native, f_xla) < 1e-12
    for key in params:
        if key == "magic" and kind == "bgk":
            continue
        assert relative(p_native[key], p_xla[key]) < 1e-12, key


def test_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend"):
        FluidStatic(D2Q9, (4, 4), backend="cuda")


def coupled_scene(dim, backend, collision):
    """A few moving, spinning grains (one across a shared node, one near a wall) in a walled
    box of fluid, float64: (params, state, step) of granjax.coupling.coupled.make_coupled."""
    cells = (20, 16) if dim == 2 else (10, 9, 8)
    dx, nu, rho_f, tau = 1e-4, 1e-6, 1000.0, 0.56
    nu_lu = (tau - 0.5) / 3.0
    dt = nu_lu * dx * dx / nu
    box = tuple(n * dx for n in cells)
    shape, solid, layers = tank_lattice(box, dx, (True,) * dim)
    kind, les = collision
    fs = FluidStatic(lattice=D2Q9 if dim == 2 else D3Q19, shape=shape,
                     collision=CollisionModel(kind, les=les), dtype="float64", solid=solid,
                     forced=False, backend=backend)
    radius = 2.1 * dx
    walls = ("floor", "ceiling", "left", "right") + (("front", "back") if dim == 3 else ())
    ds = DEMStatic(dim=dim, box=box, dt=dt / 2, max_radius=radius, walls=walls,
                   dtype="float64")
    g = (0.0, -9.81) if dim == 2 else (0.0, -9.81, 0.0)
    dp = DEMParams.create(dim, normal_stiffness=1e3, restitution=0.5, friction=0.3, gravity=g)
    cs = CouplingStatic(dx=dx, dt=dt, substeps=2, hydrodynamic_radius_ratio=0.9,
                        max_radius=radius, wall_layers=layers)
    if dim == 2:
        centres = [[6.3, 8.1], [11.0, 8.4], [16.2, 4.0]]
        spin = [[30.0], [-20.0], [10.0]]
    else:
        centres = [[2.8, 4.1, 4.0], [7.2, 4.6, 4.2]]
        spin = [[0.0, 0.0, 30.0], [10.0, -20.0, 0.0]]
    position = jnp.asarray(centres) * dx
    velocity = jnp.asarray(np.random.default_rng(6).uniform(-1, 1, position.shape) * 2e-3)
    dem0 = make_dem(ds)[0](dp, position, jnp.full((len(centres),), radius), 2500.0,
                           velocity=velocity)
    dem0 = dataclasses.replace(dem0, angular_velocity=jnp.asarray(spin).reshape(
        dem0.angular_velocity.shape))
    params = CoupledParams(fluid=fluid_params(fs, viscosity=nu_lu, smagorinsky_constant=0.3),
                           dem=dp, fluid_density=jnp.asarray(rho_f))
    init, step = make_coupled(fs, ds, cs)
    return params, init(params, dem0), step


COUPLED = {2: ("trt", True), 3: ("bgk", False)}


def coupled_runs(dim, steps, gradient):
    """{backend: (final state, gradient or None)} of `coupled_scene`; the gradient is that of
    the grains' final momentum (weighted per axis) w.r.t. the viscosity and C_s."""
    runs = {}
    for backend in ("xla", "native"):
        params, state, step = coupled_scene(dim, backend, COUPLED[dim])
        if backend == "native":
            assert "granjax_lattice_step" in jax.jit(step).lower(params, state).as_text()

        def loss(viscosity, smagorinsky, params=params, step=step, state=state):
            fluid = dataclasses.replace(params.fluid, viscosity=viscosity,
                                        smagorinsky_constant=smagorinsky)
            s = scan_steps(step, dataclasses.replace(params, fluid=fluid), state, steps,
                           segment=10)
            return jnp.sum(s.dem.velocity * s.dem.mass[:, None] * jnp.arange(1.0, dim + 1))

        final = jax.jit(lambda p, step=step, state=state: scan_steps(step, p, state, steps))
        grad = (jax.jit(jax.grad(loss, argnums=(0, 1)))(params.fluid.viscosity,
                                                        params.fluid.smagorinsky_constant)
                if gradient else None)
        runs[backend] = (final(params), grad)
    return runs


# 2D slow (12.5 s; CI's default tier ran 17.0 min of ~15): the 3D case covers the same code
@pytest.mark.parametrize("dim", (pytest.param(2, marks=pytest.mark.slow), 3))
def test_coupled_step_native_equals_xla(dim):
    """The immersed coupled step (granjax.coupling.coupled) with backend "native" runs the
    fused kernel (it is in the compiled step) with the PSM blend and its moments output;
    over 30 lattice steps of moving, spinning grains in a walled box (D2Q9 TRT + LES, D3Q19
    BGK; two DEM substeps each) the fluid, the grains and the hydrodynamic force and torque
    equal the xla backend's to 1e-12 relative (measured <= 7.1e-15)."""
    runs = coupled_runs(dim, 30, gradient=False)
    out, ref = runs["native"][0], runs["xla"][0]
    for a, b in ((out.fluid.f, ref.fluid.f), (out.dem.position, ref.dem.position),
                 (out.dem.velocity, ref.dem.velocity), (out.hydro_force, ref.hydro_force),
                 (out.hydro_torque, ref.hydro_torque)):
        assert relative(a, b) < 1e-12
    assert float(jnp.max(jnp.abs(ref.hydro_torque))) > 0


@pytest.mark.slow
@pytest.mark.parametrize("dim", (2, 3))
def test_coupled_gradient_native_equals_xla(dim):
    """jax.grad of the grains' momentum after 30 coupled steps (checkpointed every 10) with
    respect to the viscosity and C_s: native equals xla to 1e-10 relative (measured
    <= 1.9e-16; ~20 s CPU per backend to compile, so slow)."""
    runs = coupled_runs(dim, 30, gradient=True)
    for g_native, g_xla in zip(runs["native"][1], runs["xla"][1], strict=True):
        assert abs(float(g_native) - float(g_xla)) <= 1e-10 * abs(float(g_xla))
    assert float(runs["xla"][1][0]) != 0.0


def test_fallback_without_kernels_is_one_line_and_runs_xla(capsys, monkeypatch):
    """Where the kernels are not built, backend "native" says so in one line on stderr and
    the xla step runs (identical results); the report says which ran and why."""
    import granjax.lbm.solver as solver

    native.fallback.cache_clear()
    monkeypatch.setattr(solver, "available", lambda: False)
    monkeypatch.setattr(solver, "unavailable_reason", lambda: "not built (test)")
    lattice, shape = GRIDS["D2Q9"]
    static = FluidStatic(lattice, shape, CollisionModel("bgk", les=True), "float64",
                         backend="native")
    reference = FluidStatic(lattice, shape, CollisionModel("bgk", les=True), "float64")
    params = fluid_params(static, viscosity=0.04, smagorinsky_constant=0.17)
    f = initial_state(lattice, shape, "float64")
    out = make_fluid(static)[1](params, FluidState(f=f)).f
    ref = make_fluid(reference)[1](params, FluidState(f=f)).f
    assert np.array_equal(np.asarray(out), np.asarray(ref))
    assert solver.backend_in_use(static) == "xla"
    assert "not built (test)" in solver.backend_report(static)
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "not built (test)" in lines[0] and "xla" in lines[0]


def test_backend_config_key_and_override(tmp_path):
    """[fluid].backend is validated (one line naming the field), defaults to native, is
    overridden by build_from_file(..., backend=) (what `granjax run --backend` calls), and
    the run report and stored attributes say which backend ran."""
    from granjax import models
    from granjax.config import ConfigError
    from tests.scenes import cavity_toml

    path = tmp_path / "cavity.toml"
    path.write_text(cavity_toml(cells=8))
    sim, _, _ = models.build_from_file(path)
    assert sim.attrs["scene"]["backend"] == "native"
    assert sim.attrs["report"]["backend"].startswith("native")
    sim, _, _ = models.build_from_file(path, backend="xla")
    assert sim.attrs["scene"]["backend"] == "xla" and sim.attrs["report"]["backend"] == "xla"
    path.write_text(cavity_toml(cells=8).replace("[fluid]\n", "[fluid]\nbackend = 'cuda'\n"))
    with pytest.raises(ConfigError, match=r"\[fluid\]\.backend|backend"):
        models.build_from_file(path)
