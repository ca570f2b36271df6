"""Streaming: populations hop one lattice link per step.

Pull form, f_i(x, t+1) = f*_i(x - c_i, t): every cell reads its incoming populations from
its neighbours, so each output value is written once. Shifts wrap around, which makes every
axis periodic; walls are imposed afterwards by bounce-back (granjax.lbm.boundary) on the
links that crossed a solid cell.

Along a `closed` axis, one whose first and last layers are solid wall cells, what wraps
around lands only in those wall cells, which bounce-back resets: no fluid cell ever reads
it. There the shift fills with zeros instead (one `pad`, whose transpose is one `pad` back),
which is cheaper than a roll (two slices and a concatenation, whose transpose is two padded
copies and a sum) in both directions, with the same fluid populations.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from granjax.lbm.lattice import VelocitySet
from granjax.lbm.layout import components


def shift(x: jax.Array, offset, closed: tuple[bool, ...]) -> jax.Array:
    """x(r - offset) on a (*grid) plane: periodic along open axes, zero-filled along closed."""
    for axis, s in enumerate(int(o) for o in offset):
        if s == 0:
            continue
        if closed[axis]:
            config = [(0, 0, 0)] * x.ndim
            config[axis] = (s, -s, 0)
            x = jax.lax.pad(x, jnp.zeros((), x.dtype), config)
        else:
            x = jnp.roll(x, s, axis=axis)
    return x


def stream(lattice: VelocitySet, f: jax.Array,
           closed: tuple[bool, ...] | None = None) -> jax.Array:
    """Pull streaming of f (Q, *grid): periodic, or zero-filled along `closed` axes (module
    docstring; only valid where those axes end in wall layers that bounce-back resets)."""
    closed = closed or (False,) * lattice.d
    f = components(f)
    return jnp.stack([f[i] if not lattice.c[i].any() else shift(f[i], lattice.c[i], closed)
                      for i in range(lattice.q)])


def closed_axes(solid) -> tuple[bool, ...]:
    """Per axis, whether a (*grid) solid mask walls off both of its ends completely."""
    solid = np.asarray(solid, bool)
    return tuple(bool(np.all(np.take(solid, 0, axis=a)) and np.all(np.take(solid, -1, axis=a)))
                 for a in range(solid.ndim))


def unstream(lattice: VelocitySet, f: jax.Array) -> jax.Array:
    """The inverse of `stream`: f_i(x) <- f_i(x + c_i) (used to set initial states)."""
    axes = tuple(range(lattice.d))
    f = components(f)
    return jnp.stack([
        f[i] if not lattice.c[i].any()
        else jnp.roll(f[i], shift=tuple(-int(s) for s in lattice.c[i]), axis=axes)
        for i in range(lattice.q)
    ])
