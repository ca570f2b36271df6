"""The discrete equilibrium distribution.

The second-order truncation of the Maxwell-Boltzmann distribution on the lattice
(Krueger et al. 2017, eq. 3.54):

    f_i^eq = w_i rho [1 + (c_i.u)/cs2 + (c_i.u)^2/(2 cs2^2) - (u.u)/(2 cs2)]

Its zeroth and first moments are rho and rho u exactly; its second moment is
rho cs2 I + rho u u, the Euler momentum flux. It is written as f^eq = Psi kappa: a static
(Q, K') basis Psi = w_i [1, c_i, c_i c_i] times K' = 1 + D + D(D+1)/2 per-node coefficients
kappa(rho, u), the loops unrolled at trace time with the lattice vectors as constants, so XLA
sees only multiply-adds (no gathers, no einsum). The Guo source (granjax.lbm.forcing) is
Psi kappa too, which the coupled collision uses to carry both in one set of coefficients.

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
import numpy as np

from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


def tensor_pairs(d: int) -> list[tuple[int, int]]:
    """The independent (a, b), a <= b, of a symmetric D x D tensor: xx, xy, ..., yy, ..."""
    return [(a, b) for a in range(d) for b in range(a, d)]


def basis(lattice: VelocitySet) -> np.ndarray:
    """Psi (Q, K'): the columns w_i, w_i c_ia, w_i c_ia c_ib (a <= b).

    The equilibrium and the Guo source are both Psi kappa for per-node coefficients kappa
    (K' = 1 + D + D(D+1)/2), which is how the coupled collision's reverse pass stays cheap
    (granjax.lbm.moment_form).
    """
    c = np.asarray(lattice.c, dtype=np.float64)
    w = np.asarray(lattice.w, dtype=np.float64)
    cols = [w] + [w * c[:, a] for a in range(lattice.d)]
    cols += [w * c[:, a] * c[:, b] for a, b in tensor_pairs(lattice.d)]
    return np.stack(cols, axis=1)


def expand(lattice: VelocitySet, coefficients) -> list:
    """The Q planes (Psi kappa)_i for coefficients kappa (K' planes or scalars), unrolled with
    the static basis so that XLA sees only multiply-adds."""
    psi = basis(lattice)
    out = []
    for i in range(lattice.q):
        acc = None
        for k, weight in enumerate(psi[i]):
            if weight != 0:
                term = float(weight) * coefficients[k]
                acc = term if acc is None else acc + term
        out.append(acc)
    return out


def equilibrium_coefficients(lattice: VelocitySet, density_term, rho, u) -> list:
    """kappa with f^eq = Psi kappa: [density_term - rho u.u/(2 cs2), rho u_a/cs2,
    rho u_a u_b/(2 cs2^2) (off-diagonal pairs twice: (c.u)^2 holds each twice)].

    `density_term` is rho for the full equilibrium, drho = rho - 1 for the zero-centred one
    (the rest part w_i carries the 1).
    """
    inv_cs2 = 1.0 / lattice.cs2
    d = lattice.d
    usq = sum(u[a] * u[a] for a in range(d))
    out = [density_term - 0.5 * inv_cs2 * rho * usq]
    out += [inv_cs2 * rho * u[a] for a in range(d)]
    out += [(1.0 if a == b else 2.0) * 0.5 * inv_cs2 * inv_cs2 * rho * u[a] * u[b]
            for a, b in tensor_pairs(d)]
    return out


def equilibrium(lattice: VelocitySet, rho: jax.Array, u: jax.Array, *,
                zero_centred: bool = False, drho: jax.Array | None = None) -> jax.Array:
    """f^eq (Q, *grid) for density rho (*grid) [lu] and velocity u (D, *grid) [lu].

    With `zero_centred`, returns f^eq - w_i; pass `drho` = rho - 1 when it is known more
    accurately than rho itself (it is, in zero-centred storage).
    """
    if zero_centred and drho is None:
        drho = rho - 1.0
    coefficients = equilibrium_coefficients(lattice, drho if zero_centred else rho, rho,
                                            components(u))
    return jnp.stack(expand(lattice, coefficients))
