"""The discrete equilibrium distribution.

The second-order truncation of the Maxwell-Boltzmann distribution on the lattice
(Krueger et al. 2017, eq. 3.54):

    f_i^eq = w_i rho [1 + (c_i.u)/cs2 + (c_i.u)^2/(2 cs2^2) - (u.u)/(2 cs2)]

Its zeroth and first moments are rho and rho u exactly; its second moment is
rho cs2 I + rho u u, the Euler momentum flux. The loops over directions and axes are unrolled
at trace time with the integer lattice vectors as constants, so XLA sees only adds and
multiplies (no gathers, no einsum).

Zero-centred storage: in float32 the populations f_i ~ w_i carry an ulp of ~3e-8, and the
rounding of f + Omega is biased enough to drift the total mass by ~1e-4 over 10^4 steps.
Storing the deviation from the rest state, f_i - w_i (Skordos 1993, Phys. Rev. E 48, 4823;
lbmpy's "zero-centred" populations), removes the large constant from every rounding. With
`zero_centred=True` the equilibrium is returned in that form,
f_i^eq - w_i = w_i [drho + rho (...)], computed from drho = rho - 1 without forming rho - 1
in low precision.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


def project(lattice: VelocitySet, i: int, vector: jax.Array | list) -> jax.Array | float:
    """c_i . v for a (D, *grid) field `v`, built from adds and subtracts of its components."""
    out = None
    for a in range(lattice.d):
        ca = int(lattice.c[i, a])
        if ca == 0:
            continue
        term = vector[a] if ca == 1 else (-vector[a] if ca == -1 else ca * vector[a])
        out = term if out is None else out + term
    return 0.0 if out is None else out


def equilibrium(lattice: VelocitySet, rho: jax.Array, u: jax.Array, *,
                zero_centred: bool = False, drho: jax.Array | None = None) -> jax.Array:
    """f^eq (Q, *grid) for density rho (*grid) [lu] and velocity u (D, *grid) [lu].

    With `zero_centred`, returns f^eq - w_i; pass `drho` = rho - 1 when it is known more
    accurately than rho itself (it is, in zero-centred storage).
    """
    inv_cs2 = 1.0 / lattice.cs2
    u = components(u)
    usq = sum(u[a] * u[a] for a in range(lattice.d))
    if zero_centred and drho is None:
        drho = rho - 1.0
    out = []
    for i in range(lattice.q):
        cu = project(lattice, i, u)
        # The velocity part of the bracket, without its leading 1.
        shape = inv_cs2 * cu + 0.5 * inv_cs2 * inv_cs2 * cu * cu - 0.5 * inv_cs2 * usq
        wi = float(lattice.w[i])
        out.append(wi * (drho + rho * shape) if zero_centred else wi * rho * (1.0 + shape))
    return jnp.stack(out)
