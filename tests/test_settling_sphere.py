"""A sphere settling in 3D: terminal velocity against Stokes (periodic-array corrected) at low
Re and the standard drag curve (and Schiller-Naumann) at finite Re (issue 4, first must-show
bullet).

Scene: one sphere, D3Q19, Noble-Torczynski PSM (`granjax.coupling.coupled`), water-like SI
units (dx = 0.1 mm, nu = 1e-6 m^2/s, rho_f = 1000 kg/m^3) with tau setting dt. The grain
carries its weight and the explicit buoyancy (the coupling's convention), so its reduced
weight W' = (rho_s - rho_f) V g is balanced at terminal velocity by the lattice force alone.
Re is an output: the density ratio (through g) is chosen so that the reference law predicts
the target Re, and the measured velocity is compared with the reference for that W'.

Two domains, because no single box is both cheap and clean over Re = 0.1 ... 30:

* Low Re (0.1, 1): a fully periodic cube of side L. The sphere drags the fluid, so a uniform
  upward body force F on the fluid balances W'. PSM applies the fluid collision and its Guo
  source with the weight (1 - B), so the force puts F sum(1 - B) into the system per step:
  F = W' / sum(1 - B) makes the total external force zero (the box does not accelerate).
  This is the sedimentation of a simple cubic array: Hasimoto (1959), Sangani & Acrivos (1982,
  IJMF 8, 343, eq. 60 and table 1) give the drag F_SA = 6 pi mu a U K(chi), chi = d / L, with
  U the sphere's velocity relative to the volume-averaged velocity of the cell and F_SA the
  mean pressure gradient times the cell volume; the body force acts on the fluid only, so
  F_SA = W' / (1 - phi). Hence U_ref = W' / (3 pi mu d (1 - phi) K(chi)). The lattice is
  rolled by whole cells between chunks to keep the sphere mid-box (the footprint is not
  periodic); that is an exact symmetry of the periodic system.
* Finite Re (10, 30): in a periodic box the sphere settles into its own wake (the image one
  period above; the on-axis Oseen wake deficit is F / (4 pi mu z), 15 % of U at z = 8 d for
  Re = 10), so a cube is useless there. We use a tall box, laterally periodic, with no-slip
  floor and ceiling and no fluid body force; the sphere starts 3 d below the ceiling and
  the run stops 4 d above the floor. The lateral period must be wide: the wake drags the
  volume flux F / (rho_f U) down with the sphere, and in a closed box it returns upward
  through the rest of the cross-section, a counterflow 3 pi C / (Re (W / d)^2) of U
  (C = C_D Re / 24): at Re 30 2.5 % for W = 6 d, 1.1 % for 9 d, 0.6 % for 12 d; at Re 10
  5.0 % for 6 d, 2.1 % for 9 d. Measured at Re 30, 6 cells per d: U / U_SN = 0.937, 0.950,
  0.954 for W = 6, 9, 12 d, on a W^-2 line to 0.1 %.
  The reference is the standard drag curve of an unbounded sphere as fitted by Clift, Grace
  & Weber (1978, table 5.2); Schiller-Naumann (1933) lies 2.5 to 4 % below that curve in C_D
  here (checked against numerical drag values in
  `test_standard_drag_curve_matches_numerical_sphere_drag`), and its ratio is printed too.

Numbers recorded here are measured on this 2-core machine (see each test); docs/coupling.md,
section "Settling sphere (3D)", keeps the table and the PSM radius findings.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.coupling.coupled import (
    CoupledParams,
    CouplingStatic,
    make_coupled,
    tank_lattice,
    unit_factors,
)
from granjax.coupling.footprint import footprint
from granjax.coupling.psm import psm_weight
from granjax.dem.model import DEMParams, DEMStatic, make_dem
from granjax.lbm.collision import CollisionModel
from granjax.lbm.lattice import D3Q19
from granjax.lbm.solver import FluidStatic, fluid_params
from granjax.validation.array_drag import SANGANI_ACRIVOS_SC, sangani_acrivos_cubic

DX, NU, RHO_F = 1e-4, 1e-6, 1000.0          # [m], [m^2/s], [kg/m^3]


def schiller_naumann(re: float) -> float:
    """C_D Re / 24 = 1 + 0.15 Re^0.687 (Schiller & Naumann 1933, Re < 1000)."""
    return 1.0 + 0.15 * re**0.687


def clift_grace_weber(re: float) -> float:
    """C_D Re / 24 of the standard drag curve, Clift, Grace & Weber (1978), Bubbles, Drops and
    Particles, table 5.2: 1 + 0.1315 Re^(0.82 - 0.05 log10 Re) for 0.01 < Re <= 20,
    1 + 0.1935 Re^0.6305 for 20 <= Re <= 260."""
    if not 0.01 < re <= 260.0:
        raise ValueError(f"Re = {re:g} is outside 0.01 ... 260")
    if re <= 20.0:
        return 1.0 + 0.1315 * re ** (0.82 - 0.05 * math.log10(re))
    return 1.0 + 0.1935 * re**0.6305


def terminal_velocity(drag_factor: Callable[[float], float], weight: float, d: float
                      ) -> float:
    """Terminal velocity [m/s] where 3 pi mu d U drag_factor(Re) = W' (fixed point)."""
    u = weight / (3 * math.pi * RHO_F * NU * d)
    for _ in range(200):
        u = weight / (3 * math.pi * RHO_F * NU * d * drag_factor(u * d / NU))
    return u


def schiller_naumann_velocity(weight: float, d: float) -> float:
    """Terminal velocity [m/s] under Schiller-Naumann drag."""
    return terminal_velocity(schiller_naumann, weight, d)


def test_standard_drag_curve_matches_numerical_sphere_drag():
    """The transcribed Clift-Grace-Weber curve against the rigid-sphere drag coefficients
    tabulated by Pruppacher & Klett (Microphysics of Clouds and Precipitation, table 10.1:
    C_D = 4.29 at Re 10, 2.11 at Re 30) within 1 % (their three-digit rounding plus the
    fit's scatter; measured -0.7 % and +0.6 %). Schiller-Naumann sits 3.2 % below both values,
    which is why the finite-Re settling tests take the standard curve as their reference."""
    for re, c_d in ((10.0, 4.29), (30.0, 2.11)):
        assert abs(24 / re * clift_grace_weber(re) / c_d - 1) < 0.01
        assert 0.96 < 24 / re * schiller_naumann(re) / c_d < 0.975


@dataclasses.dataclass
class Settled:
    velocity: np.ndarray      # sphere's downward velocity per lattice step [m/s]
    relative: float           # terminal velocity relative to the reference frame [m/s]
    steps: int
    wall_s: float
    weight: float             # reduced weight W' [N]
    d: float                  # diameter [m]
    phi: float                # solid fraction of the box


def _drift(v: np.ndarray, window: int) -> float:
    """Relative change of the mean velocity between the last two windows."""
    last, before = np.mean(v[-window:]), np.mean(v[-2 * window:-window])
    return abs(last - before) / abs(last)


def _settle(*, d_lu: float, cells: tuple[int, int, int], tau: float, weight_fn, rho_ratio: float,
            walled: bool, collision: str = "bgk", dtype: str = "float32", chunk: int = 200,
            max_steps: int = 4000, window: int = 600, steady_tol: float = 2e-3,
            backend: str = "xla") -> Settled:
    """Run one settling sphere until terminal; gravity along -y.

    weight_fn(d [m]) -> W' [N] (the target-Re choice). Periodic (walled=False): stops when the
    velocity's range over the last `window` steps is below `steady_tol` of its value, and
    returns the velocity relative to the box-mean lattice velocity. Walled (laterally
    periodic, floor and ceiling): starts 3 d below the ceiling, stops 4 d above the floor, and
    returns the mean over the last `window` steps.
    """
    nu_lu = (tau - 0.5) / 3.0
    dt = nu_lu * DX * DX / NU
    box = tuple(n * DX for n in cells)
    d = d_lu * DX
    radius = 0.5 * d
    if walled:
        shape, solid, layers = tank_lattice(box, DX, (False, True, False))
        walls = ("floor", "ceiling")
        start = [0.5 * box[0], box[1] - 3 * d, 0.5 * box[2]]
    else:
        shape, solid, layers = tuple(cells), None, (0, 0, 0)
        walls = ()
        start = [0.5 * b for b in box]
    fs = FluidStatic(lattice=D3Q19, shape=shape, collision=CollisionModel(collision),
                     dtype=dtype, solid=solid, forced=not walled, backend=backend)
    ds = DEMStatic(dim=3, box=box, dt=dt, max_radius=radius, walls=walls, dtype="float64")
    weight = weight_fn(d)
    rho_s = rho_ratio * RHO_F
    g = weight / ((rho_s - RHO_F) * math.pi / 6 * d**3)
    dp = DEMParams.create(3, normal_stiffness=1e3, restitution=0.5, friction=0.3,
                          gravity=(0.0, -g, 0.0))
    cs = CouplingStatic(dx=DX, dt=dt, substeps=1, hydrodynamic_radius_ratio=1.0,
                        max_radius=radius, wall_layers=layers)
    dem0 = make_dem(ds)[0](dp, jnp.asarray([start]), jnp.array([radius]), rho_s)
    force_unit, _ = unit_factors(cs, ds, jnp.asarray(RHO_F))
    n_nodes = math.prod(shape)
    body = (0.0, 0.0, 0.0)
    if not walled:
        fp = footprint(cs.node_coordinates(jnp.asarray([start])), jnp.array([radius / DX]),
                       shape, cs.stencil)
        b_sum = float(jnp.sum(psm_weight(jnp.minimum(fp.gamma, 1.0), tau)))
        body = (0.0, weight / float(force_unit) / (n_nodes - b_sum), 0.0)
    params = CoupledParams(fluid=fluid_params(fs, viscosity=nu_lu, body_force=body), dem=dp,
                           fluid_density=jnp.asarray(RHO_F))
    init, step = make_coupled(fs, ds, cs)
    state = init(params, dem0)
    # init builds hydro_torque in the fluid dtype, step returns the DEM dtype: align them so
    # a float32 lattice can carry a float64 DEM through lax.scan.
    state = dataclasses.replace(state, hydro_torque=state.hydro_torque.astype(jnp.float64))
    c = jnp.asarray(D3Q19.c, jnp.float64)

    @jax.jit
    def run(s):
        s, v = jax.lax.scan(lambda s, _: (step(params, s), s.dem.velocity[0, 1]), s, None,
                            length=chunk)
        return s, -v, jnp.einsum("q...,qd->d", s.fluid.f.astype(jnp.float64), c)[1]

    lattice_velocity = DX / dt
    history, relative = [], 0.0
    t0 = time.time()
    steps = 0
    while steps < max_steps:
        state, v, momentum_y = run(state)
        steps += chunk
        history.append(np.asarray(v))
        v_all = np.concatenate(history)
        if walled:
            relative = float(np.mean(v_all[-window:]))
            if float(state.dem.position[0, 1]) < 4 * d:
                break
            continue
        # the box-mean lattice velocity (the sphere's interior nodes move with it)
        mean_down = -float(momentum_y) / n_nodes * lattice_velocity
        relative = float(v_all[-1]) - mean_down
        shift = int(round((start[1] - float(state.dem.position[0, 1])) / DX))
        if abs(shift) >= 4:
            state = dataclasses.replace(
                state, fluid=dataclasses.replace(state.fluid,
                                                 f=jnp.roll(state.fluid.f, shift, axis=2)),
                dem=dataclasses.replace(state.dem,
                                        position=state.dem.position.at[0, 1].add(shift * DX)))
        if steps >= 2 * window and _drift(v_all, window) < steady_tol:
            break
    phi = math.pi / 6 * d_lu**3 / math.prod(cells)
    return Settled(velocity=np.concatenate(history), relative=relative, steps=steps,
                   wall_s=time.time() - t0, weight=weight, d=d, phi=phi)


def _periodic_case(re_target: float, d_lu: float, box_lu: int, tau: float, **kw):
    """Periodic cube at a target Re; returns (U / U_ref, measured Re, result)."""
    chi = d_lu / box_lu
    phi = math.pi / 6 * chi**3
    k = sangani_acrivos_cubic(chi)

    def weight_fn(d):
        u = re_target * NU / d
        return 3 * math.pi * RHO_F * NU * d * u * (1 - phi) * k

    res = _settle(d_lu=d_lu, cells=(box_lu,) * 3, tau=tau, weight_fn=weight_fn,
                  rho_ratio=kw.pop("rho_ratio", 1.5), walled=False, **kw)
    u_ref = res.weight / (3 * math.pi * RHO_F * NU * res.d * (1 - phi) * k)
    re = res.relative * res.d / NU
    print(f"Re {re:.3f}  U/U_ref {res.relative / u_ref:.4f}  K {k:.4f}  steps {res.steps}  "
          f"wall {res.wall_s:.0f} s")
    return res.relative / u_ref, re, res


def test_periodic_array_drag_series_matches_hasimoto():
    """The transcribed Sangani-Acrivos series agrees with Hasimoto's (1959) expansion
    1/K = 1 - 1.7601 phi^(1/3) + phi - 1.5593 phi^2 (+ O(phi^(8/3))) to the order of the
    first neglected term (3.9799 phi^(8/3), times K^2 < 4) plus the rounding of 1.7601, for
    chi = d / L <= 0.25 (measured: 1e-6 at chi = 0.05 ... 0.125, 1e-5 at 0.25); its first
    coefficients are Hasimoto's: a_1 = 1.7601 (pi/6)^(1/3), a_2 = a_1^2, a_3 = a_1^3 - pi/6."""
    a1 = 1.7601 * (math.pi / 6) ** (1 / 3)
    assert abs(SANGANI_ACRIVOS_SC[1] - a1) < 2e-4
    assert abs(SANGANI_ACRIVOS_SC[2] - a1**2) < 1e-3
    assert abs(SANGANI_ACRIVOS_SC[3] - (a1**3 - math.pi / 6)) < 1e-3
    for chi in (0.05, 0.1, 0.125, 0.25):
        phi = math.pi / 6 * chi**3
        hasimoto = 1.0 / (1 - 1.7601 * phi ** (1 / 3) + phi - 1.5593 * phi**2)
        bound = 4 * 3.9799 * phi ** (8 / 3) + 5e-5 * phi ** (1 / 3)
        assert abs(sangani_acrivos_cubic(chi) / hasimoto - 1) < bound


@pytest.mark.slow  # CI's default tier measured ~20 min of ~15 (2026-12-24)
def test_settling_sphere_stokes_periodic_reduced():
    """Re ~ 0.1 in a periodic cube, 8 cells per diameter, L = 4 d (chi = 0.25, K = 1.530),
    BGK tau = 0.7, float32: terminal velocity within 5 % of the Sangani-Acrivos value.

    Measured: U / U_ref = 1.032 (Re 0.103; 1.0325 after 2400 steps, 1.0324 after 3000), 50 s
    on the shared 2 cores (90 s under heavy load). The sphere settles 3.2 % too fast: PSM's
    hydrodynamic radius is slightly below the geometric one, and the gap grows with tau
    (+8.6 % at tau = 1, +20 % at tau = 1.5, same box; float64 gives the float32 value to
    0.3 %). The Oseen length d / Re = 10 d exceeds the box, so inertia is screened and the
    Stokes-array reference is exact. Steadiness: the slowest fluid mode decays in
    L^2 / (4 pi^2 nu) = 390 steps, so 2400 steps are 6 e-folds (the ratio moves by 1e-4 from
    2400 to 3000 steps). The check on the last two 600-step windows (1 %) only guards that:
    the sphere crosses one cell in 1250 steps, so the windows differ by the footprint's
    lattice aliasing (measured 0.4-0.6 %), not by a drift.
    """
    ratio, re, res = _periodic_case(0.1, 8.0, 32, 0.7, max_steps=2400)
    assert _drift(res.velocity, 600) < 1e-2                  # terminal, to the aliasing
    assert 0.08 < re < 0.12
    assert abs(ratio - 1.0) < 0.05


@pytest.mark.slow
def test_settling_sphere_re1_periodic():
    """Re ~ 1, same periodic cube (8 cells per diameter, L = 4 d, BGK tau = 0.7, float32):
    within 5 % of the Sangani-Acrivos (Stokes-array) value.

    Measured: U / U_ref = 1.028 at Re 1.03 (3000 steps, 80 s here; the lattice is rolled to
    keep the sphere mid-box). The ratio moved by -0.5 % from Re 0.1 to 1: in an ordered array
    whose period is a few Oseen lengths d / Re the inertial drag correction is screened, so
    the Stokes-array value remains the reference; multiplying it by Schiller-Naumann's
    isolated-sphere factor 1.15 would be wrong here (the measured U would then sit 18 % above).
    """
    ratio, re, res = _periodic_case(1.0, 8.0, 32, 0.7, max_steps=3000)
    assert _drift(res.velocity, 600) < 1e-2
    assert 0.8 < re < 1.2
    assert abs(ratio - 1.0) < 0.05


def _tall_box_case(re_target: float, d_lu: float, width_d: int, height_d: int, tau: float,
                   rho_ratio: float, max_steps: int, window: int):
    """Laterally periodic tall box; returns (U / U_CGW, U / U_SN, measured Re, result).

    On the native backend (the compiled lattice and coupling kernels, about 2x the xla step
    in 3D, docs/lbm.md; the xla backend where they are not built): these two are the slow
    tier's longest lattice runs, and they check the kernels against the published drag
    curve; the periodic cases above keep the xla backend."""
    def weight_fn(d):
        u = re_target * NU / d
        return 3 * math.pi * RHO_F * NU * d * u * schiller_naumann(re_target)

    width, height = int(width_d * d_lu), int(height_d * d_lu)
    res = _settle(d_lu=d_lu, cells=(width, height, width), tau=tau, weight_fn=weight_fn,
                  rho_ratio=rho_ratio, walled=True, chunk=100, max_steps=max_steps,
                  window=window, backend="native")
    u_cgw = terminal_velocity(clift_grace_weber, res.weight, res.d)
    u_sn = schiller_naumann_velocity(res.weight, res.d)
    re = res.relative * res.d / NU
    print(f"Re {re:.2f}  U/U_CGW {res.relative / u_cgw:.4f}  U/U_SN {res.relative / u_sn:.4f}  "
          f"steps {res.steps}  wall {res.wall_s:.0f} s")
    return res.relative / u_cgw, res.relative / u_sn, re, res


@pytest.mark.slow
def test_settling_sphere_re30_tall_box():
    """Re ~ 30: tall box 12 d x 22 d x 12 d (laterally periodic, floor and ceiling), 6 cells
    per diameter, BGK tau = 0.5375 (U = 0.060 lu, Ma 0.10), rho_s / rho_f = 1.27: terminal
    velocity within 5 % of the standard drag curve (Clift, Grace & Weber 1978).

    Measured: U / U_CGW = 0.981 at Re 28.6 (U / U_SN = 0.954), 1800 steps, 305 s of CPU
    here (xla); native (2026-12-24): 0.9809 and 0.9542 at Re 28.63, 121 s of stepping, the
    test 153 s. Causes of the old 6 d-wide result (U / U_SN = 0.937), measured with
    out/settling_sphere/probe.py: the lateral period's return flow (U / U_SN = 0.937, 0.950,
    0.954 at W = 6, 9, 12 d; a W^-2 fit puts the unbounded value at 0.960, so -2.6 % at 6 d
    and -0.6 % here, against the counterflow estimate 2.5 % and 0.6 %); Schiller-Naumann's
    own deficit against the standard curve (3.9 % in C_D, 2.7 % in U); resolution is small
    (8 cells per d: +0.3 %). The remaining 1.4 % below the standard curve in an unbounded box
    is PSM at 6 cells per d, the plateau (still creeping by +0.05 % per d of fall) and
    Mach 0.1. Terminal: the velocity moved by 0.2 % over the last 5 d of fall. Against
    Schiller-Naumann alone it is 4.6 % slow, not asserted: that margin is smaller than
    Schiller-Naumann's own 3 to 4 % scatter about the standard curve.
    """
    ratio, ratio_sn, re, res = _tall_box_case(30.0, 6.0, 12, 22, 0.5375, 1.27, 3000, 600)
    assert _drift(res.velocity, 300) < 5e-3
    assert 25.0 < re < 32.0
    assert abs(ratio - 1.0) < 0.05


@pytest.mark.slow
def test_settling_sphere_re10_tall_box():
    """Re ~ 10: tall box 9 d x 22 d x 9 d (laterally periodic, floor and ceiling), 6 cells per
    diameter, BGK tau = 0.575 (U = 0.040 lu), rho_s / rho_f = 1.2: within 5 % of the
    standard drag curve (Clift, Grace & Weber 1978) and of Schiller-Naumann.

    Measured: U / U_CGW = 0.991, U / U_SN = 0.972 at Re 9.72 (2500 steps, 233 s of CPU here,
    xla); native (2026-12-24): 0.9912 and 0.9721 at Re 9.72, 114 s of stepping, the test
    152 s (84 s with OMP_NUM_THREADS=1, as the test workers run it; 292 s on xla in a clean
    clone's slow tier).
    In the former 6 d wide box it was U / U_SN = 0.950 at Re 9.5: the return flow is larger
    at low Re (estimate 5.0 % of U at W = 6 d, 2.1 % at 9 d; the measured +2.3 % from 6 d to
    9 d gives 4.2 % and 1.9 % with the W^-2 law). Schiller-Naumann is 2.5 % below the
    standard curve in C_D at Re 9.7 (1.9 % in U).
    """
    ratio, ratio_sn, re, res = _tall_box_case(10.0, 6.0, 9, 22, 0.575, 1.2, 3000, 600)
    assert _drift(res.velocity, 300) < 5e-3
    assert 8.0 < re < 12.0
    assert abs(ratio - 1.0) < 0.05
    assert abs(ratio_sn - 1.0) < 0.05
