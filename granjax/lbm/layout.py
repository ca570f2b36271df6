"""Per-direction views of stacked lattice fields, written for reverse mode.

Every operator unrolls its loops over the Q directions (or D axes) at trace time and works on
the (*grid) slices f_i of a stacked (Q, *grid) array. Forward, indexing `f[i]` and
`jnp.unstack(f)` compile to the same fused slices. Reverse mode differs: the transpose of each
`f[i]` is a zero-padded full (Q, *grid) array, so an operator that reads Q slices of f hands
back Q padded copies, and the sum of the ~40 copies a coupled step produced was one loop over
40 equally aligned 4 MB streams that missed cache on nearly every load (measured: 240 ms of
the 360 ms reverse step of the default 2D collapse, against 6 ms for the forward step).
`jnp.unstack` transposes to a single `stack` of the per-direction cotangents instead.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp


def components(x: jax.Array | Sequence[jax.Array]) -> tuple[jax.Array, ...]:
    """The slices x[0], x[1], ... of a stacked field along its first axis (a tuple or list,
    already split, is returned as a tuple)."""
    if isinstance(x, (tuple, list)):
        return tuple(x)
    return jnp.unstack(x)
