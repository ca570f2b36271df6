"""The compiled contacts kernel (granjax.native.contacts, backend "native") against its pure-JAX
reference (granjax.dem.model._all_forces, backend "xla"), forward and reverse, through DEM
steps under lax.scan, under vmap, and repeated.

Each scene mixes the hard cases of the law (checked by `coverage`, so no case is missing
silently): pairs and wall slots that stick and that slide on the Coulomb cap, contacts in
their onset step (|v_n| dt > delta: the dashpots' partial weight), listed pairs that do not
touch, padding slots, the gate's face and its edge, rolling springs on their cap.
"""

import dataclasses
import functools
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import native

pytestmark = pytest.mark.skipif(not native.available(),
                                reason=f"no compiled kernels: {native.unavailable_reason()}")

from granjax.dem.model import (  # noqa: E402
    DEMParams,
    DEMState,
    DEMStatic,
    _all_forces,
    _native_forces,
    make_advance,
    make_dem,
)
from granjax.dem.particles import moment_of_inertia, particle_mass  # noqa: E402
from granjax.native.contacts import make_contact_forces  # noqa: E402
from granjax.run.scan import scan_steps  # noqa: E402
from tests.test_dem_neighbours import RADIUS, _compacting_scene  # noqa: E402

R = 1.0e-3  # grain radius [m]


def listed_state(static, params, position, radius, velocity, omega, density):
    """A DEMState without a jax-md list (what the contact forces read): every pair within
    the cutoff plus skin once, in canonical order, and 5 padding slots (N, N) (what jax-md
    allocates, without its compile time)."""
    n, dim = position.shape
    reach = 2 * static.max_radius + static.neighbour_skin
    j, i = np.nonzero(np.tril(np.linalg.norm(position[:, None] - position[None], axis=-1)
                              < reach, -1).T)
    order = np.lexsort((j, i))
    idx = np.concatenate([np.stack([j[order], i[order]]), np.full((2, 5), n)], 1)
    dtype = jnp.dtype(static.dtype)
    mass = particle_mass(jnp.asarray(radius, dtype), density, dim)
    zeros = jnp.zeros((idx.shape[1], dim), dtype)
    wall_zeros = jnp.zeros((n, len(static.wall_slots), dim), dtype)
    return DEMState(
        position=jnp.asarray(position, dtype), velocity=jnp.asarray(velocity, dtype),
        angular_velocity=jnp.asarray(omega, dtype), force=jnp.zeros((n, dim), dtype),
        torque=jnp.zeros(omega.shape, dtype), radius=jnp.asarray(radius, dtype), mass=mass,
        inertia=moment_of_inertia(mass, jnp.asarray(radius, dtype), dim),
        pair_spring=zeros, pair_rolling=zeros if static.rolling else None,
        wall_spring=wall_zeros, wall_rolling=wall_zeros if static.rolling else None,
        neighbours=SimpleNamespace(idx=jnp.asarray(idx, jnp.int32)), time=jnp.zeros((), dtype))


def scene(dim, rolling, dtype="float64", seed=0, neighbour_list=True):
    """(static, params, state) of 40 grains near the floor, a side wall and the gate, with
    random velocities, spins and springs, one pair and one wall contact in their onset step
    and a grain sliding on the floor. Without `neighbour_list` the state holds only the
    pair indices (`listed_state`), enough for the contact forces, not for a step."""
    rng = np.random.default_rng(seed)
    n = 40
    box = (0.02, 0.02) if dim == 2 else (0.012, 0.012, 0.012)
    radius = R * (1 + 0.05 * rng.uniform(-1, 1, n))
    position = rng.uniform(1.5 * R, np.array(box) - 1.5 * R, (n, dim))
    position[:, 1] = rng.uniform(0.95 * R, 6 * R, n)
    velocity = rng.normal(0.0, 0.05, (n, dim))
    centre = 0.5 * np.array(box)
    velocity[:6] = 0.0

    def place(k, x, y):
        position[k] = centre
        position[k, 0], position[k, 1] = x, y

    # an onset pair high above the rest: delta = 2e-7 m approached at 0.1 m/s (1e-6 m a step)
    place(0, centre[0], 15 * R)
    place(1, centre[0] + radius[0] + radius[1] - 2e-7, 15 * R)
    velocity[0, 0], velocity[1, 0] = 0.05, -0.05
    # an onset wall contact: 2e-7 m into the right wall, moving into it
    place(2, box[0] - radius[2] + 2e-7, 15 * R)
    velocity[2, 0] = 0.1
    # a grain sliding on the floor at 0.5 m/s, 1e-6 m deep (below the gate's lower edge)
    place(3, 0.3 * box[0], radius[3] - 1e-6)
    velocity[3, 0] = 0.5
    # a pair sliding past each other at 1 m/s, 1e-6 m deep
    place(4, 0.25 * box[0], 12 * R)
    place(5, 0.25 * box[0] + radius[4] + radius[5] - 1e-6, 12 * R)
    velocity[4, 1], velocity[5, 1] = 0.5, -0.5
    walls = ("floor", "left", "right") + (("front", "back") if dim == 3 else ())
    static = DEMStatic(dim=dim, box=box, dt=1e-5, max_radius=1.05 * R, walls=walls,
                       gate=True, rolling=rolling, dtype=dtype)
    params = DEMParams.create(dim, normal_stiffness=1e3, restitution=0.6, friction=0.4,
                              wall_restitution=0.5, wall_friction=0.3,
                              tangential_damping_ratio=0.3, rolling_friction=0.1,
                              rolling_damping_ratio=0.2, gate_position=0.5 * box[0],
                              gate_bottom=3e-3, dtype=dtype)
    omega = rng.normal(0.0, 30.0, (n, 1 if dim == 2 else 3))
    if neighbour_list:
        state = make_dem(static)[0](params, position, radius, 2500.0, velocity=velocity,
                                    angular_velocity=omega)
    else:
        state = listed_state(static, params, position, radius, velocity, omega, 2500.0)
    # springs of 1e-5 m on pairs and 1e-4 m on walls (some stick, some reach the cap), nearly
    # in their contact's tangent plane as carried history is (a spring along the normal makes
    # the carry's rescale ill-conditioned: its derivative goes as 1 / |projection|^2)
    j, i = np.asarray(state.neighbours.idx)
    real = j < n
    j, i = np.minimum(j, n - 1), np.minimum(i, n - 1)
    branch = np.where(real[:, None], position[j] - position[i], 1.0)
    pair_normal = branch / np.linalg.norm(branch, axis=-1, keepdims=True)

    def springs(normal, size):
        spring = rng.normal(0.0, size, normal.shape)
        spring -= 0.9 * np.sum(spring * normal, -1, keepdims=True) * normal
        return jnp.asarray(spring, dtype)

    def wall_springs(size):
        return jnp.asarray(rng.normal(0.0, size, state.wall_spring.shape), dtype)

    state = dataclasses.replace(
        state, pair_spring=springs(pair_normal, 1e-5), wall_spring=wall_springs(1e-4),
        pair_rolling=springs(pair_normal, 1e-5) if rolling else None,
        wall_rolling=wall_springs(1e-4) if rolling else None)
    return static, params, state


def coverage(static, params, state):
    """Counts of (touching, sliding on the Coulomb cap) pairs and wall slots and whether the
    onset-step pair and wall contact are there, from the reference law: a contact slides
    where its new spring changes when friction is lifted 1e6-fold, and touches where its
    new spring is not zero (0 exactly off contact, from the law's `where`)."""
    free = dataclasses.replace(params, friction=params.friction * 1e6,
                               wall_friction=params.wall_friction * 1e6)
    capped, uncapped = both(static, params, state)[0], both(static, free, state)[0]
    counts = {}
    for name, k in (("pair", 2), ("wall", 4)):
        touching = jnp.any(capped[k] != 0.0, -1)
        slide = jnp.any(jnp.abs(capped[k] - uncapped[k]) > 1e-12, -1)
        counts[name] = (int(jnp.sum(touching)), int(jnp.sum(slide & touching)))
    # onset: |v_n| dt > delta (the scene places one pair and one wall contact there)
    x, v, r = (np.asarray(a) for a in (state.position, state.velocity, state.radius))
    pair_overlap = r[0] + r[1] - np.linalg.norm(x[1] - x[0])
    wall_overlap = x[2, 0] + r[2] - static.box[0]
    counts["onset"] = (0 < pair_overlap < abs(v[1, 0] - v[0, 0]) * static.dt,
                       0 < wall_overlap < abs(v[2, 0]) * static.dt)
    return counts


@functools.cache
def kernel_of(dim, dtype, rolling, dt):
    return make_contact_forces(dim, dtype, rolling, dt)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _both(static, dt, params, state, idx):
    kernel = kernel_of(static.dim, static.dtype, static.rolling, dt)
    args = (params, state, state.position, state.velocity, state.angular_velocity, state.time,
            idx, state.pair_spring, state.pair_rolling)
    force, torque, pair, wall = _all_forces(static, *args, dt)
    xla = (force, torque, pair.spring, pair.rolling_spring, wall.spring, wall.rolling_spring)
    return xla, _native_forces(static, kernel, *args)


def both(static, params, state, dt=None):
    """The xla and the native contact forces, torques and springs at the state (one
    compilation per static and dt)."""
    dt = static.dt if dt is None else dt
    return _both(static, dt, params, dataclasses.replace(state, neighbours=None),
                 state.neighbours.idx)


def relative_error(a, b):
    """max |a - b| / max |a| over every array of two pytrees (None leaves skipped)."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return max(float(jnp.max(jnp.abs(x - y)) / max(float(jnp.max(jnp.abs(x))), 1e-300))
               for x, y in zip(la, lb, strict=True) if x.size)


def contact_vjps(static, params, state, seed=1):
    """The VJPs of (force, torque, springs) w.r.t. params, positions, velocities, spins,
    springs, radii and masses for one random cotangent, xla and native."""
    kernel = make_contact_forces(static.dim, static.dtype, static.rolling, static.dt)

    def forces(use_kernel):
        def f(p, x, v, w, ps, pr, ws, wr, r, m):
            s = dataclasses.replace(state, radius=r, mass=m, wall_spring=ws, wall_rolling=wr)
            if use_kernel:
                return _native_forces(static, kernel, p, s, x, v, w, state.time,
                                      state.neighbours.idx, ps, pr)
            force, torque, pair, wall = _all_forces(static, p, s, x, v, w, state.time,
                                                    state.neighbours.idx, ps, pr, static.dt)
            return (force, torque, pair.spring, pair.rolling_spring, wall.spring,
                    wall.rolling_spring)
        return f

    primals = (params, state.position, state.velocity, state.angular_velocity,
               state.pair_spring, state.pair_rolling, state.wall_spring, state.wall_rolling,
               state.radius, state.mass)
    out = jax.jit(forces(False))(*primals)
    rng = np.random.default_rng(seed)
    cot = jax.tree_util.tree_map(lambda o: jnp.asarray(rng.normal(size=o.shape), o.dtype), out)

    @jax.jit
    def vjps(primals, cot):
        return tuple(jax.vjp(forces(k), *primals)[1](cot) for k in (False, True))

    return vjps(primals, cot)


def test_contacts_kernel_matches_xla_2d_rolling():
    """2D with rolling, pairs, walls and the gate, float64: forces, torques and the four
    springs equal the xla backend's to 1e-12 relative (measured 7e-16). The scene covers
    sliding and sticking pairs and walls, the onset step, listed pairs that do not touch
    and padding slots. (The reverse, 3D and float32 are in the slow tier: the xla VJP's
    compile alone takes ~5 s.)"""
    static, params, state = scene(2, rolling=True, neighbour_list=False)
    counts = coverage(static, params, state)
    assert 0 < counts["pair"][1] < counts["pair"][0] < state.neighbours.idx.shape[1]
    assert 0 < counts["wall"][1] < counts["wall"][0]
    assert all(counts["onset"])
    assert relative_error(*both(static, params, state)) < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("dim,rolling", [(2, True), (2, False), (3, False), (3, True)])
def test_contacts_kernel_matches_xla(dim, rolling):
    """2D and 3D, with and without rolling, float64: forces, torques and springs (also
    without spring growth, dt = 0) and their VJP w.r.t. params, positions, velocities,
    spins, springs, radii and masses for a random cotangent, native = xla to 1e-12 relative
    (measured <= 1.2e-15 forward, <= 1.1e-13 reverse: the rolling spring's cotangent, where
    the carry's rescale divides by |p|^2)."""
    static, params, state = scene(dim, rolling, neighbour_list=False)
    counts = coverage(static, params, state)
    assert counts["pair"][1] > 0 and counts["wall"][0] > 0 and all(counts["onset"])
    assert relative_error(*both(static, params, state)) < 1e-12
    assert relative_error(*both(static, params, state, dt=0.0)) < 1e-12
    assert relative_error(*contact_vjps(static, params, state)) < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("dim", [2, 3])
def test_contacts_kernel_float32_bound(dim):
    """float32 with rolling: forces, torques and springs within 4e-6 of each one's scale
    (measured 1.9e-7 in 2D, 3.6e-7 in 3D: the kernel rounds the dashpot's factor, the
    normal and the per-grain sums in another order than XLA)."""
    static, params, state = scene(dim, True, dtype="float32", neighbour_list=False)
    xla, nat = both(static, params, state)
    assert relative_error(xla, nat) < 4e-6


def steps_loss(static, params, state, n_steps):
    """A scalar of the state after n_steps DEM steps (lax.scan), differentiable in the law's
    parameters, the initial positions and velocities."""
    step = make_dem(static)[1]

    def loss(fit, position, velocity):
        p = dataclasses.replace(params, normal_stiffness=fit[0], restitution=fit[1],
                                friction=fit[2], wall_friction=fit[3])
        s = dataclasses.replace(state, position=position, velocity=velocity)
        final = scan_steps(step, p, s, n_steps)
        weights = jnp.linspace(0.5, 1.5, final.position.size).reshape(final.position.shape)
        return (jnp.sum(weights * final.position) + 1e-3 * jnp.sum(final.velocity ** 2)
                + jnp.sum(final.angular_velocity) * 1e-6)

    p = params
    fit = jnp.stack([p.normal_stiffness, p.restitution, p.friction, p.wall_friction])
    return loss, (fit, state.position, state.velocity)


@pytest.mark.slow
@pytest.mark.parametrize("dim,rolling", [(2, True), (3, False)])
def test_gradient_through_steps_matches_xla_and_differences(dim, rolling):
    """jax.grad through 20 DEM steps under lax.scan w.r.t. k_n, e, mu_p, mu_wall and the
    initial positions and velocities: native equals xla to 1e-12 relative (measured 3e-16
    in 2D, 6e-15 in 3D) and central differences (h = 1e-6 relative, along a random
    direction for the positions and velocities) to 4e-5 relative for the parameters
    (measured <= 3.8e-6, mu_p in 2D; the others <= 4.6e-7) and 2e-6 for the directions
    (measured <= 1.7e-7): the differences' truncation and round-off."""
    static, params, state = scene(dim, rolling)
    grads = {}
    for backend in ("xla", "native"):
        loss, args = steps_loss(dataclasses.replace(static, backend=backend), params, state, 20)
        grads[backend] = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(*args)
    assert relative_error(grads["xla"], grads["native"]) < 1e-12
    loss = jax.jit(loss)
    fit, x, v = args
    rng = np.random.default_rng(3)
    for k in range(4):  # each law parameter
        h = 1e-6 * float(fit[k])
        up, down = fit.at[k].add(h), fit.at[k].add(-h)
        fd = (loss(up, x, v) - loss(down, x, v)) / (2 * h)
        g = grads["native"][0][k]
        assert abs(float(g - fd)) <= 4e-5 * abs(float(fd)), (k, g, fd)
    for which, base in ((1, x), (2, v)):
        direction = jnp.asarray(rng.normal(size=base.shape))
        h = 1e-6 * float(jnp.max(jnp.abs(base)))
        plus, minus = [x, v], [x, v]
        plus[which - 1], minus[which - 1] = base + h * direction, base - h * direction
        fd = (loss(fit, *plus) - loss(fit, *minus)) / (2 * h)
        g = jnp.sum(grads["native"][which] * direction)
        assert abs(float(g - fd)) <= 2e-6 * abs(float(fd)), (which, g, fd)


@pytest.mark.slow
def test_vmap_is_one_launch_equal_to_members():
    """vmap over three frictions through 5 steps: one custom call in the batched program
    (not a loop of three), each member bitwise equal to its own run (the kernel loops over
    the batch with the same code per member)."""
    static, params, state = scene(3, rolling=True)
    static = dataclasses.replace(static, backend="native")
    step = make_dem(static)[1]
    frictions = jnp.asarray([0.2, 0.4, 0.6])

    def run(mu):
        return scan_steps(step, dataclasses.replace(params, friction=mu), state, 5)

    batched = jax.jit(jax.vmap(run))
    text = batched.lower(frictions).as_text()
    assert text.count("granjax_contact_forces") == 1
    together = batched(frictions)
    for k, mu in enumerate(frictions):
        alone = jax.jit(run)(mu)
        for a, b in zip(jax.tree_util.tree_leaves(together), jax.tree_util.tree_leaves(alone),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b))


def test_threaded_batch_equals_serial_members():
    """A batch big enough for the kernel's threaded path (members x (pair slots + wall
    slots) above csrc/contacts.cc's kParallelWork = 2^17: rows and flags first, one sum pass
    after) against each member alone, which takes the serial path (each pair's row added as
    it is made): forces, torques and springs equal bit for bit, forward and transpose, since
    both add in one order (pair by pair, i's side then j's, then the walls)."""
    static, params, state = scene(3, rolling=True)
    n, pairs = state.position.shape[0], state.neighbours.idx.shape[1]
    slots = state.wall_spring.shape[1]
    members = (1 << 17) // (pairs + n * slots) + 2
    frictions = jnp.linspace(0.2, 0.6, members)
    kernel = kernel_of(static.dim, static.dtype, static.rolling, static.dt)
    idx = state.neighbours.idx
    stateless = dataclasses.replace(state, neighbours=None)

    def forces(mu, velocity):
        p = dataclasses.replace(params, friction=mu)
        return _native_forces(static, kernel, p, stateless, state.position, velocity,
                              state.angular_velocity, state.time, idx, state.pair_spring,
                              state.pair_rolling)

    def with_vjp(mu, velocity):
        out, pullback = jax.vjp(forces, mu, velocity)
        return out, pullback(jax.tree_util.tree_map(jnp.ones_like, out))

    velocities = jnp.broadcast_to(state.velocity, (members,) + state.velocity.shape)
    together = jax.jit(jax.vmap(with_vjp))(frictions, velocities)
    alone_fn = jax.jit(with_vjp)
    for k in (0, members // 2, members - 1):
        alone = alone_fn(frictions[k], state.velocity)
        for a, b in zip(jax.tree_util.tree_leaves(together), jax.tree_util.tree_leaves(alone),
                        strict=True):
            np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b))


@pytest.mark.slow
def test_native_steps_bitwise_repeatable():
    """The same 10 native steps and their gradient twice: equal bit for bit (every sum over
    pairs runs in a fixed order on one thread)."""
    static, params, state = scene(3, rolling=True, dtype="float32")
    loss, args = steps_loss(dataclasses.replace(static, backend="native"), params, state, 10)
    run = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    first, second = run(*args), run(*args)
    for a, b in zip(jax.tree_util.tree_leaves(first), jax.tree_util.tree_leaves(second),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_native_steps_match_xla_across_a_neighbour_rebuild():
    """150 DEM steps of the 2D rolling scene in float64, long enough for the sliding grains
    (0.5-1 m/s) to move beyond half the skin and rebuild the neighbour list (the springs
    remapped into it): the same lists, and every state field native = xla to 1e-12
    relative (measured 1.2e-15, the rolling springs)."""
    static, params, state = scene(2, rolling=True)
    finals = {}
    for backend in ("xla", "native"):
        step = make_dem(dataclasses.replace(static, backend=backend))[1]
        finals[backend] = jax.jit(lambda p, s, step=step: scan_steps(step, p, s, 150))(
            params, state)
    assert not np.array_equal(np.asarray(finals["xla"].neighbours.idx),
                              np.asarray(state.neighbours.idx))       # a rebuild happened
    np.testing.assert_array_equal(np.asarray(finals["xla"].neighbours.idx),
                                  np.asarray(finals["native"].neighbours.idx))
    fields = ("position", "velocity", "angular_velocity", "pair_spring", "pair_rolling",
              "wall_spring", "wall_rolling", "force", "torque")
    assert relative_error([getattr(finals["xla"], f) for f in fields],
                          [getattr(finals["native"], f) for f in fields]) < 1e-12


@pytest.mark.slow
def test_native_overflow_recovery_matches_xla():
    """tests/test_dem_neighbours' compacting pile (64 discs falling into a heap, buffers
    allocated tight, several overflows re-run with grown buffers and remapped springs) with
    the native contacts ends where the xla one does: positions within 4e-9 R (measured
    4.0e-10 R after 1,250 steps, round-off grown by the pile's collisions; a lost spring
    shows at ~1e-3 R) and velocities, spins and springs within 3e-8 of their scale
    (measured <= 2.7e-9)."""
    static, params, _, start = _compacting_scene(1.0, 0)
    finals = {}
    for backend in ("xla", "native"):
        native_static = dataclasses.replace(static, backend=backend)
        advance = make_advance(native_static, make_dem(native_static)[1])
        state = start
        for _ in range(5):
            state = advance(params, state, 250)
        finals[backend] = state
    xla, nat = finals["xla"], finals["native"]
    assert xla.neighbours.max_occupancy > start.neighbours.max_occupancy   # it overflowed
    assert nat.neighbours.max_occupancy == xla.neighbours.max_occupancy
    np.testing.assert_allclose(np.asarray(nat.position), np.asarray(xla.position), rtol=0,
                               atol=4e-9 * RADIUS)
    fields = ("velocity", "angular_velocity", "pair_spring", "wall_spring")
    assert relative_error([getattr(xla, f) for f in fields],
                          [getattr(nat, f) for f in fields]) < 3e-8
