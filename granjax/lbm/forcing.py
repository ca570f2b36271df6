"""Guo forcing: the body-force source term of the lattice-Boltzmann equation.

Guo, Zheng & Shi (2002) give the source that reproduces Navier-Stokes with a force density F
without discrete-lattice errors (Krueger et al. 2017, eq. 6.14):

    S_i = (1 - omega/2) w_i [ (c_i - u)/cs2 + (c_i.u) c_i / cs2^2 ] . F

with u the half-force-shifted velocity. The term splits into an odd part w_i (c_i.F)/cs2 and
an even part w_i [(c_i.u)(c_i.F)/cs2^2 - u.F/cs2]; for two-relaxation-time collision each part
takes the prefactor of the rate that relaxes its parity (Ginzburg et al. 2008), which is what
keeps the TRT magic-parameter solutions exact with a force. With one rate it is Guo's term.

The source is returned on its own (not folded into the collision) so that the partially
saturated method can weight it: f* = f + (1 - B)(Omega_fluid + S) + B Omega_solid.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from granjax.lbm.equilibrium import expand, tensor_pairs
from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


def guo_coefficients(lattice: VelocitySet, u, force, omega_plus, omega_minus) -> list:
    """kappa with S = Psi kappa (granjax.lbm.equilibrium.basis): the odd part
    (1 - omega-/2) F/cs2 and the even part (1 - omega+/2) [(u F + F u)/(2 cs2^2), -u.F/cs2]
    (off-diagonal pairs u_a F_b + u_b F_a, as (c.u)(c.F) holds them)."""
    inv_cs2 = 1.0 / lattice.cs2
    odd = (1.0 - 0.5 * omega_minus) * inv_cs2
    even = 1.0 - 0.5 * omega_plus
    uf = sum(u[a] * force[a] for a in range(lattice.d))
    out = [-even * inv_cs2 * uf]
    out += [odd * force[a] for a in range(lattice.d)]
    out += [even * inv_cs2 * inv_cs2 * (u[a] * force[a] if a == b
                                        else u[a] * force[b] + u[b] * force[a])
            for a, b in tensor_pairs(lattice.d)]
    return out


def guo_source(lattice: VelocitySet, u: jax.Array, force: jax.Array,
               omega_plus: jax.Array | float,
               omega_minus: jax.Array | float | None = None) -> jax.Array:
    """S (Q, *grid) for velocity u (D, *grid) and force density `force` (D, *grid) or (D,).

    `omega_plus` relaxes the even moments (it sets the viscosity); `omega_minus` the odd ones,
    defaulting to `omega_plus` (BGK). Both may be fields (*grid) or scalars [lu].
    """
    if force.ndim == 1:
        force = force.reshape(force.shape + (1,) * (u.ndim - 1))
    if omega_minus is None:
        omega_minus = omega_plus
    coefficients = guo_coefficients(lattice, components(u), components(force), omega_plus,
                                    omega_minus)
    return jnp.stack(expand(lattice, coefficients))
