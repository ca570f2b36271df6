"""Moments of the populations: density, momentum, velocity, momentum flux.

With a body force F the physical velocity is not the plain first moment: Guo, Zheng & Shi
(2002) show that second-order accuracy needs the half-step shift

    rho u = sum_i c_i f_i + F/2          (Krueger et al. 2017, eq. 6.25)

and that the same u must enter the equilibrium and the forcing term. `macroscopic` applies
the shift when a force is given.

With `zero_centred=True` the populations passed in are f_i - w_i (see
granjax.lbm.equilibrium); the rest part carries unit density and no momentum, so only the
density needs the 1 added back.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


def density(f: jax.Array) -> jax.Array:
    """rho = sum_i f_i, shape (*grid) [lu]."""
    return jnp.sum(f, axis=0)


def momentum(lattice: VelocitySet, f: jax.Array) -> jax.Array:
    """sum_i c_i f_i, shape (D, *grid) [lu] (no force shift)."""
    f = components(f)
    comps = []
    for a in range(lattice.d):
        plus = [f[i] for i in range(lattice.q) if lattice.c[i, a] == 1]
        minus = [f[i] for i in range(lattice.q) if lattice.c[i, a] == -1]
        comps.append(sum(plus[1:], plus[0]) - sum(minus[1:], minus[0]))
    return jnp.stack(comps)


def macroscopic(lattice: VelocitySet, f: jax.Array, force: jax.Array | None = None, *,
                zero_centred: bool = False) -> tuple[jax.Array, jax.Array]:
    """(rho, u): density (*grid) and velocity (D, *grid) [lu], Guo-shifted by `force`.

    `force` is a body-force density (D, *grid) or (D,) [lu], or None.
    """
    rho = density(f) + 1.0 if zero_centred else density(f)
    j = momentum(lattice, f)
    force = None if force is None else components(_broadcast_force(force, j))
    return rho, jnp.stack(guo_velocity(rho, components(j), force))


def guo_velocity(rho: jax.Array, momentum: Sequence, force: Sequence | None = None) -> list:
    """u_a = (j_a + F_a / 2) / rho per component (Guo, Zheng & Shi 2002): j and F as
    sequences of D planes (F's may be scalars), F None for no force."""
    if force is None:
        return [j / rho for j in momentum]
    return [(j + 0.5 * fa) / rho for j, fa in zip(momentum, force, strict=True)]


def momentum_flux_neq(lattice: VelocitySet, f: jax.Array, feq: jax.Array) -> jax.Array:
    """Non-equilibrium momentum flux Pi^neq_ab = sum_i c_ia c_ib (f_i - f_i^eq).

    Returned as the D(D+1)/2 independent components (xx, xy, ..., yy, ...), shape (K, *grid).
    """
    neq = components(f - feq)
    comps = []
    for a in range(lattice.d):
        for b in range(a, lattice.d):
            terms = [(int(lattice.c[i, a] * lattice.c[i, b]), i) for i in range(lattice.q)
                     if lattice.c[i, a] * lattice.c[i, b] != 0]
            acc = None
            for sign, i in terms:
                term = neq[i] if sign > 0 else -neq[i]
                acc = term if acc is None else acc + term
            comps.append(acc)
    return jnp.stack(comps)


def _broadcast_force(force: jax.Array, like: jax.Array) -> jax.Array:
    force = jnp.asarray(force, like.dtype)
    if force.ndim == 1:
        return force.reshape(force.shape + (1,) * (like.ndim - 1))
    return force
