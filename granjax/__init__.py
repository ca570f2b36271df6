"""granjax: a differentiable lattice-Boltzmann / discrete-element simulator of immersed
granular flows, written in JAX for inverse rheology fitting.

The package follows the jax-md habit of functions that return functions: a scene is turned
into static configuration (closed over) and a traced parameter pytree (passed in), so the same
step can be jitted, scanned, differentiated and vmapped.
"""

from granjax import _xla_flags

# Before any JAX computation: XLA:CPU reduction settings (see granjax._xla_flags).
_xla_flags.apply()

__version__ = "0.1.0"
