"""Walls: half-way bounce-back on a solid mask, with a moving-wall correction.

A population that would stream out of a solid cell is replaced by the one that left the fluid
cell towards the wall, reflected: the wall sits half-way between the last fluid cell and the
first solid cell, and the scheme is second-order accurate there (Krueger et al. 2017, sec.
5.3.3). For a wall moving with velocity u_w the reflected population picks up the momentum
of the wall (Ladd's correction; Krueger et al. 2017, eq. 5.27):

    f_i(x, t+1) = f*_opp(i)(x, t) + 2 w_i rho (c_i . u_w) / cs2     if x - c_i is solid.

Everything geometric is precomputed on the host from static masks: which links of which
fluid cells hit a wall, and which of those walls move. Only the wall velocity is traced.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


@dataclasses.dataclass(frozen=True, eq=False)
class BounceBack:
    """Static link masks for half-way bounce-back.

    Attributes:
      solid: (*grid) bool, True on wall cells.
      links: (Q, *grid) bool, fluid cell x whose neighbour x - c_i is solid.
      moving_links: (Q, *grid) float, 2 w_i / cs2 on links whose solid neighbour moves, else 0.
    """

    solid: np.ndarray
    links: np.ndarray
    moving_links: np.ndarray


def _shift(mask: np.ndarray, c: np.ndarray) -> np.ndarray:
    """mask(x - c) with periodic wrap (the same convention as pull streaming)."""
    return np.roll(mask, shift=tuple(int(s) for s in c), axis=tuple(range(mask.ndim)))


def make_bounce_back(lattice: VelocitySet, solid: np.ndarray,
                     moving: np.ndarray | None = None) -> BounceBack:
    """Precompute link masks from a solid mask and an optional mask of moving wall cells."""
    solid = np.asarray(solid, dtype=bool)
    moving = np.zeros_like(solid) if moving is None else np.asarray(moving, bool) & solid
    fluid = ~solid
    links = np.stack([_shift(solid, lattice.c[i]) & fluid for i in range(lattice.q)])
    moving_links = np.stack([
        (_shift(moving, lattice.c[i]) & fluid) * (2.0 * lattice.w[i] / lattice.cs2)
        for i in range(lattice.q)])
    return BounceBack(solid=solid, links=links, moving_links=moving_links)


def bounce_back(lattice: VelocitySet, walls: BounceBack, f_post: jax.Array,
                f_streamed: jax.Array, rho: jax.Array | None = None,
                wall_velocity: jax.Array | None = None, *,
                zero_centred: bool = False) -> jax.Array:
    """Replace the streamed populations on wall links by their reflections.

    f_post: post-collision populations (Q, *grid) before streaming; f_streamed: after.
    rho (*grid) and wall_velocity (D,) [lu] enter only the moving-wall term.
    Solid cells are reset to the rest equilibrium at unit density, which keeps them finite
    (they are outside the flow and never read by fluid cells except through the links);
    with `zero_centred` populations that rest state is 0. Reflection is shift-invariant
    (w_i = w_opp(i)), so nothing else depends on the storage.
    """
    dtype = f_post.dtype
    moves = wall_velocity is not None and bool(walls.moving_links.any())
    f_post, f_streamed = components(f_post), components(f_streamed)
    out = []
    for i in range(lattice.q):
        if not walls.links[i].any():
            fi = f_streamed[i]
        else:
            reflected = f_post[int(lattice.opp[i])]
            if moves and walls.moving_links[i].any():
                cu = sum(int(lattice.c[i, a]) * wall_velocity[a] for a in range(lattice.d))
                reflected = reflected + jnp.asarray(walls.moving_links[i], dtype) * rho * cu
            fi = jnp.where(walls.links[i], reflected, f_streamed[i])
        rest = 0.0 if zero_centred else float(lattice.w[i])
        out.append(jnp.where(walls.solid, jnp.asarray(rest, dtype), fi))
    return jnp.stack(out)
