"""Permeability of a fixed bed of spheres with link-wise interpolated bounce-back: the
reference that separates a packing's own permeability from the coupling's (issue 20).

The coupled scenes put grains on the lattice as partially saturated cells (Noble &
Torczynski 1998), a node-wise blend that leaks through the one-to-two-cell pore throats of a
dense packing at 4-6 cells per diameter (experiments/psm_guo_shift.md: k / k_KC 1.2-9.7,
decided by tau). Whether the poured packing itself is as permeable as Kozeny-Carman says is a
separate question, and this module answers it with the standard method for fixed porous
media: each lattice link that crosses a sphere's surface bounces its population back at the
surface's sub-cell distance q along the link, by the linear interpolation of Bouzidi,
Firdaouss & Lallemand (2001, Phys. Fluids 13, 3452, their Eqs. 5):

    q <  1/2:  f_ib(x, t+1) = 2q f*_i(x) + (1 - 2q) f*_i(x - c_i)
    q >= 1/2:  f_ib(x, t+1) = f*_i(x) / (2q) + (2q - 1) / (2q) f*_ib(x)

(f* post-collision, ib the opposite of i, x the fluid node, x + c_i inside the sphere; where
x - c_i is solid too the link falls back to plain half-way bounce-back; the default), or
the central linear interpolation (CLI) of Ginzburg & d'Humieres (2003, Phys. Rev. E 68,
066614; Ginzburg, Verhaeghe & d'Humieres 2008, Commun. Comput. Phys. 3, 427):

    f_ib(x, t+1) = f*_i(x) + k (f*_i(x - c_i) - f*_ib(x)),   k = (1 - 2q) / (1 + 2q),

with TRT at Lambda = 3/16, whose closure depends on Lambda and q only, so the steady
permeability does not depend on tau. Measured on the simple cubic array at solid fraction
0.343 (d = 13.9 cells): CLI K / K_ZH = 1.0041, 1.0035, 1.0034 at tau 0.5245, 0.6, 1.0;
Bouzidi's 1.0019, 0.9948, 0.9637 (tests/test_link_bounce_back.py). But CLI does not settle
in the poured packing's window (4 cells per d, tau 0.8671: k / k_KC 29 and still growing
after 20,000 steps, against Bouzidi's steady 1.23 after 3,200), where links with q near 0
meet in the contacts' narrow gaps; so Bouzidi is the default, and its tau dependence is
stated beside every packing result (experiments/psm_guo_shift.md). Fixed geometry only: no
grain moves, nothing here is differentiated or used by the scenes.

Geometry (host, numpy): the spheres' centres and radii in node units (node n at
coordinate n), a periodic box; a node is solid when it lies inside any sphere; q of a link
from a fluid node is the first crossing of the segment x -> x + c_i with any sphere near it
(periodic images included). Drive: a body force g along x on the fluid nodes (Guo's
antisymmetric source, velocity u = (j + g / 2) / rho); Darcy: k = nu U / g with U the
superficial velocity (the fluid's momentum over every node of the box).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from granjax.lbm.collision import MAGIC_POISEUILLE, omega_minus_from_magic, viscosity_from_tau
from granjax.lbm.equilibrium import equilibrium
from granjax.lbm.lattice import D3Q19
from granjax.lbm.reference import guo_source
from granjax.lbm.stream import stream


@dataclasses.dataclass(frozen=True)
class LinkGeometry:
    """solid (nx, ny, nz) bool; for each direction i, the interpolation weights of the
    population re-entering a fluid node along the opposite of i: a, b, c (Q, nx, ny, nz), so
    f_ib(x) = a f*_i(x) + b f*_i(x - c_i) + c f*_ib(x) where link (x, i) is cut (cut True)."""
    solid: np.ndarray
    cut: np.ndarray
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    q: np.ndarray


def _images(centres: np.ndarray, radii: np.ndarray, shape: Sequence[int]
            ) -> tuple[np.ndarray, np.ndarray]:
    """Every sphere and its periodic images that reach into the box (within one cell)."""
    period = np.asarray(shape, np.float64)
    shifts = np.stack(np.meshgrid(*[[-1.0, 0.0, 1.0]] * 3, indexing="ij"), -1).reshape(-1, 3)
    out_c, out_r = [], []
    for s in shifts:
        c = centres + s * period
        keep = np.all((c + radii[:, None] > -1.5) & (c - radii[:, None] < period + 0.5), axis=1)
        out_c.append(c[keep])
        out_r.append(radii[keep])
    return np.concatenate(out_c), np.concatenate(out_r)


def _first_crossing(x: np.ndarray, e: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                    near: np.ndarray) -> np.ndarray:
    """Smallest t in (0, 1] with |x + t e - C| = R over the candidate spheres `near` (K,)
    of each link (M links, M x K indices, -1 padding); inf where none."""
    c = centres[np.maximum(near, 0)]                        # (M, K, 3)
    r = radii[np.maximum(near, 0)]
    rel = x[:, None, :] - c
    ee = float(e @ e)
    half_b = np.einsum("mkd,d->mk", rel, e)
    cc = np.einsum("mkd,mkd->mk", rel, rel) - r * r
    disc = half_b * half_b - ee * cc
    root = np.sqrt(np.maximum(disc, 0.0))
    t = (-half_b - root) / ee                               # entry point
    ok = (near >= 0) & (disc >= 0) & (cc > 0) & (t > 0) & (t <= 1.0 + 1e-12)
    return np.min(np.where(ok, t, np.inf), axis=1)


SCHEMES = ("bouzidi", "cli")


def sphere_links(centres: np.ndarray, radii: np.ndarray, shape: Sequence[int],
                 scheme: str = "bouzidi") -> LinkGeometry:
    """The solid nodes and the cut links of fixed spheres in a periodic box (node units);
    `scheme` the interpolation (module docstring)."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme = {scheme!r}: one of {', '.join(SCHEMES)}")
    lattice = D3Q19
    centres = np.asarray(centres, np.float64)
    radii = np.asarray(radii, np.float64)
    shape = tuple(int(n) for n in shape)
    all_c, all_r = _images(centres, radii, shape)
    solid = np.zeros(math.prod(shape), bool)
    for c, r in zip(all_c, all_r, strict=True):
        lo = np.maximum(np.floor(c - r), 0).astype(int)
        hi = np.minimum(np.ceil(c + r), np.asarray(shape) - 1).astype(int)
        if np.any(hi < lo):
            continue
        sub = np.stack(np.meshgrid(*[np.arange(lo[a], hi[a] + 1) for a in range(3)],
                                   indexing="ij"), -1).reshape(-1, 3)
        inside = np.sum((sub - c) ** 2, axis=1) < r * r
        flat = np.ravel_multi_index(sub[inside].T, shape)
        solid[flat] = True
    solid = solid.reshape(shape)
    q_all = np.full((lattice.q,) + shape, np.inf)
    cvec = np.asarray(lattice.c)
    # the fluid nodes with a solid neighbour, and the spheres nearest each
    boundary = ~solid & np.any(np.stack([np.roll(solid, tuple(-cvec[i]), axis=(0, 1, 2))
                                         for i in range(1, lattice.q)]), axis=0)
    nodes_b = np.argwhere(boundary)
    slot = np.full(shape, -1, np.int64)
    slot[tuple(nodes_b.T)] = np.arange(len(nodes_b))
    near_all = _near_spheres(nodes_b.astype(np.float64), all_c, all_r)
    for i in range(1, lattice.q):
        target = (nodes_b + cvec[i]) % np.asarray(shape)
        hit = solid[tuple(target.T)]
        links = nodes_b[hit]
        if len(links) == 0:
            continue
        x = links.astype(np.float64)
        near = near_all[slot[tuple(links.T)]]
        t = _first_crossing(x, cvec[i].astype(np.float64), all_c, all_r, near)
        # a solid target with no crossing found (round-off at a tangent): half-way
        t = np.where(np.isfinite(t), t, 0.5)
        q_all[(i,) + tuple(links.T)] = t
    cut = np.isfinite(q_all)
    q = np.where(cut, q_all, 0.0)
    a = np.zeros_like(q)
    b = np.zeros_like(q)
    cc = np.zeros_like(q)
    for i in range(1, lattice.q):
        behind = np.roll(solid, shift=tuple(cvec[i]), axis=(0, 1, 2))   # solid at x - c_i
        if scheme == "cli":
            kappa = np.where(cut[i] & ~behind, (1 - 2 * q[i]) / (1 + 2 * q[i]), 0.0)
            a[i] = np.where(cut[i], 1.0, 0.0)
            b[i] = kappa
            cc[i] = -kappa
            continue
        small = cut[i] & (q[i] < 0.5) & ~behind
        fallback = cut[i] & (q[i] < 0.5) & behind
        large = cut[i] & (q[i] >= 0.5)
        a[i] = np.where(small, 2 * q[i], 0.0) + np.where(fallback, 1.0, 0.0) \
            + np.where(large, 1.0 / np.maximum(2 * q[i], 1e-300), 0.0)
        b[i] = np.where(small, 1 - 2 * q[i], 0.0)
        cc[i] = np.where(large, (2 * q[i] - 1) / np.maximum(2 * q[i], 1e-300), 0.0)
    return LinkGeometry(solid=solid, cut=cut, a=a, b=b, c=cc, q=q)


def _near_spheres(x: np.ndarray, centres: np.ndarray, radii: np.ndarray, count: int = 6,
                  chunk: int = 4096) -> np.ndarray:
    """(M, count) indices of the spheres whose surfaces are nearest each point (a link of
    length <= sqrt 2 from a fluid node can only cross a sphere whose surface is that close,
    and a dense packing puts at most a few there)."""
    count = min(count, len(centres))
    out = np.empty((len(x), count), np.int64)
    for start in range(0, len(x), chunk):
        part = x[start:start + chunk]
        gap = np.sqrt(np.sum((part[:, None, :] - centres[None]) ** 2, axis=-1)) - radii[None]
        out[start:start + chunk] = np.argpartition(gap, count - 1, axis=1)[:, :count]
    return out


def make_step(geo: LinkGeometry, tau: float, force: float,
              magic: float = MAGIC_POISEUILLE):
    """One TRT step with the body force `force` [lu] along x on the fluid and the cut
    links' interpolated bounce-back; returns step(f) -> f. The bulk is the project's own
    lattice (equilibrium, Guo's source with each parity's rate, pull streaming); only the
    cut links are new here."""
    lattice = D3Q19
    w = jnp.asarray(lattice.w)[:, None, None, None]
    opp = np.asarray(lattice.opp)
    c = jnp.asarray(np.asarray(lattice.c), jnp.float64)
    omega_p = 1.0 / tau
    omega_m = omega_minus_from_magic(omega_p, magic)
    fluid = jnp.asarray(~geo.solid)
    cut = jnp.asarray(geo.cut)
    a, b, cc = (jnp.asarray(x) for x in (geo.a, geo.b, geo.c))
    g = jnp.asarray([force, 0.0, 0.0])[:, None, None, None]

    def step(f):
        rho = jnp.sum(f, axis=0)
        u = (jnp.einsum("qd,q...->d...", c, f) + 0.5 * g * rho) / rho
        feq = equilibrium(lattice, rho, u)
        neq, neq_opp = f - feq, (f - feq)[opp]
        post = (f - omega_p * 0.5 * (neq + neq_opp) - omega_m * 0.5 * (neq - neq_opp)
                + guo_source(lattice, u, g * rho, omega_p, omega_m))
        post = jnp.where(fluid[None], post, w)
        pulled = stream(lattice, post)
        # link (x, i) cut: the population along opp[i] re-enters x from the surface
        bounced = a * post + b * pulled + cc * post[opp]
        # opp is an involution: population k re-enters from link (x, opp[k])
        return jnp.where(cut[opp], bounced[opp], pulled)

    return step


@dataclasses.dataclass(frozen=True)
class Permeability:
    k: float              # [cells^2]
    superficial: float    # U [lu]
    porosity_nodes: float
    steps: int
    change: float         # relative change of U over the last chunk


def permeability(geo: LinkGeometry, tau: float, *, force: float = 1e-6, chunk: int = 200,
                 max_steps: int = 20000, steady: float = 1e-5) -> Permeability:
    """Run the fixed bed from rest to a steady Darcy flux; k = nu U / g [cells^2]."""
    lattice = D3Q19
    step = make_step(geo, tau, force)
    shape = geo.solid.shape
    f = jnp.broadcast_to(jnp.asarray(lattice.w, jnp.float64)[:, None, None, None],
                         (lattice.q,) + shape)
    c = jnp.asarray(np.asarray(lattice.c), jnp.float64)
    fluid = jnp.asarray(~geo.solid, jnp.float64)
    total = math.prod(shape)

    @jax.jit
    def run(f):
        f = jax.lax.fori_loop(0, chunk, lambda _, f: step(f), f)
        rho = jnp.sum(f, axis=0)
        j = jnp.einsum("q...,q->...", f, c[:, 0]) + 0.5 * force * rho
        return f, jnp.sum(j * fluid) / total

    previous, steps, change, u = None, 0, math.inf, 0.0
    while steps < max_steps:
        f, u = run(f)
        u = float(u)
        steps += chunk
        if not math.isfinite(u):
            raise FloatingPointError(f"link bounce-back: the flux went non-finite at step {steps}")
        if previous is not None:
            change = abs(u - previous) / abs(u)
            if change < steady:
                break
        previous = u
    nu = viscosity_from_tau(lattice, tau)
    return Permeability(k=nu * u / force, superficial=u,
                        porosity_nodes=float(1 - geo.solid.mean()), steps=steps, change=change)
