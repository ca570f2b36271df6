"""Streaming: populations hop one lattice link per step.

Pull form, f_i(x, t+1) = f*_i(x - c_i, t): every cell reads its incoming populations from
its neighbours, so each output value is written once. Shifts wrap around, which makes every
axis periodic; walls are imposed afterwards by bounce-back (granjax.lbm.boundary) on the
links that crossed a solid cell.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


def stream(lattice: VelocitySet, f: jax.Array) -> jax.Array:
    """Periodic pull streaming of f (Q, *grid)."""
    axes = tuple(range(lattice.d))
    f = components(f)
    return jnp.stack([
        f[i] if not lattice.c[i].any()
        else jnp.roll(f[i], shift=tuple(int(s) for s in lattice.c[i]), axis=axes)
        for i in range(lattice.q)
    ])


def unstream(lattice: VelocitySet, f: jax.Array) -> jax.Array:
    """The inverse of `stream`: f_i(x) <- f_i(x + c_i) (used to set initial states)."""
    axes = tuple(range(lattice.d))
    f = components(f)
    return jnp.stack([
        f[i] if not lattice.c[i].any()
        else jnp.roll(f[i], shift=tuple(-int(s) for s in lattice.c[i]), axis=axes)
        for i in range(lattice.q)
    ])
