"""XLA:CPU settings granjax relies on, applied when the package is imported.

YNNPACK reduction fusions. jaxlib 0.10 hands reductions on CPU to YNNPACK ("ynn_fusion"
thunks). For the reductions a lattice step and its reverse mode are full of, sums over the Q
populations of a (Q, *grid) product, that path is measured 27x slower than XLA's own loop
(13.3 ms vs 0.49 ms for sum(a * b, axis=0) on a (9, 467, 247) float32 array, this machine),
and those fusions took a quarter of the XLA time of the reverse pass of the default 2D
collapse (270 of 1070 ms over 10 lattice steps, `benchmarks/profile_reverse.py`; 14 % of its
wall time once removed, 0.79 -> 0.68 s). The flag below turns
those fusions off. It is added only to an XLA_FLAGS that does not already name it, so a user
setting stays; only for the jaxlib series it was measured on, because XLA aborts on a flag it
does not know; and it must be in the environment before JAX creates its CPU client (the
first computation), which importing granjax first guarantees.
"""

from __future__ import annotations

import os

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="
KNOWN_JAXLIB_SERIES = ("0.10.",)


def apply() -> bool:
    """Add the flag to XLA_FLAGS if it applies; True if XLA_FLAGS now holds it."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_experimental_ynn_fusion_type" in flags:
        return True
    try:
        from jaxlib.version import __version__ as jaxlib_version
    except ImportError:
        return False
    if not jaxlib_version.startswith(KNOWN_JAXLIB_SERIES):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {YNN_FLAG}".strip()
    return True
