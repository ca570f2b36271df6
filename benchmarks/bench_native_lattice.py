"""The compiled lattice step (backend "native") beside the xla backend and the machine's
memory-bandwidth bound, all measured in the same run; and the gradient's cost.

For D2Q9 1024^2 and D3Q19 128^3, float32, periodic TRT with a uniform body force (the
collision granjax's scenes run), this measures, alternating the programs, medians of
--repeats calls of `steps` steps under `lax.scan`, each jitted once:

- xla: `granjax.lbm.make_fluid` with backend "xla" (the pure-JAX step);
- native: the same static configuration with backend "native" (granjax.native.lattice:
  one fused pass per step, C++ through jax.ffi, OpenMP over the cores);
  both under `lax.scan(..., unroll=2)`: a custom call cannot write the loop's carry in
  place (it reads its neighbours), so XLA copies its output into the carry every step
  (one extra read and write of the state) unless two steps ping-pong between two buffers
  in one loop body. "native, scan_steps" is the same kernel through
  `granjax.run.scan.scan_steps` as it stands (no unroll), copy included;
- bound: a STREAM-like scale (y = a x in a jitted `fori_loop`, buffers reused as the
  solver's) over an array the size of the populations, read + write counted: the bandwidth
  of the memory level the lattice lives in; bound = bandwidth / (2 Q sizeof(float)) MLUPS
  (72 B per update for D2Q9, 152 B for D3Q19);
- gradient: value_and_grad of sum(f_T^2) with respect to the viscosity and the initial
  populations through `scan_steps` with a checkpoint every 10 steps, as a multiple of the
  same backend's forward (unroll=2) over the same steps; for D3Q19 on a 64^3 grid (the xla
  gradient at 128^3 took 8 GB and was killed on the shared 24 GB machine).

    .venv/bin/python benchmarks/bench_native_lattice.py [--quick] [--repeats 5]

Machines here are shared: the load average is printed before and after; compare ratios
measured in one run, not single timings across runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax.native as native  # noqa: E402
from granjax.lbm import (  # noqa: E402
    CollisionModel,
    FluidState,
    FluidStatic,
    fluid_params,
    get_lattice,
    make_fluid,
)

try:  # the driver's module is being moved (issue 22)
    from granjax.run.scan import scan_steps  # noqa: E402
except ImportError:
    from granjax.run.scan import scan_steps  # noqa: E402

CASES = {"D2Q9": (1024, 1024), "D3Q19": (128, 128, 128)}
QUICK = {"D2Q9": (256, 256), "D3Q19": (48, 48, 48)}
GRADIENT_GRIDS = {"D3Q19": (64, 64, 64)}  # memory: see the module docstring
VISCOSITY = 0.1  # tau = 0.8


def bandwidth_run(n_elements: int, loops: int = 10):
    """A call that scales an n_elements float32 array `loops` times; bytes moved per call."""
    run = jax.jit(lambda v: jax.lax.fori_loop(0, loops, lambda i, v: v * 1.0000001, v))
    box = {"x": jnp.ones((n_elements,), jnp.float32)}

    def go():
        box["x"] = run(box["x"])
        box["x"].block_until_ready()

    return go, loops * 2 * n_elements * 4


def lattice_programs(name: str, shape, steps: int, backend: str):
    """(forward, gradient) calls of `steps` steps for one backend."""
    lattice = get_lattice(name)
    static = FluidStatic(lattice, tuple(shape), CollisionModel("trt"), "float32",
                         backend=backend)
    params = fluid_params(static, viscosity=VISCOSITY,
                          body_force=[1e-6] + [0.0] * (lattice.d - 1))
    init, step = make_fluid(static)
    rng = np.random.default_rng(0)
    state = init(params, u=0.01 * rng.standard_normal((lattice.d, *shape)))
    forward = jax.jit(lambda p, s: jax.lax.scan(lambda s, _: (step(p, s), None), s, None,
                                                length=steps, unroll=2)[0])
    plain = jax.jit(lambda p, s: scan_steps(step, p, s, steps))

    def loss(p, f):
        final = scan_steps(step, p, FluidState(f=f), steps, segment=10)
        return jnp.sum(final.f ** 2)

    gradient = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    box = {"s": state}

    def go_forward():
        box["s"] = forward(params, box["s"])
        box["s"].f.block_until_ready()

    def go_plain():
        box["s"] = plain(params, box["s"])
        box["s"].f.block_until_ready()

    def go_gradient():
        jax.block_until_ready(gradient(params, state.f))

    return go_forward, go_plain, go_gradient


def medians(programs: dict, repeats: int) -> dict:
    """Median wall time [s] of each program, the programs alternating, after a warm-up."""
    for fn in programs.values():
        fn()
    times = {k: [] for k in programs}
    for _ in range(repeats):
        for key, fn in programs.items():
            t0 = time.perf_counter()
            fn()
            times[key].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small grids, < 1 minute")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", default=None, help="D2Q9 or D3Q19")
    args = parser.parse_args(argv)
    if not native.available():
        print(f"native kernels unavailable ({native.unavailable_reason()}): nothing to "
              "compare")
        return
    cases = QUICK if args.quick else CASES
    if args.only:
        cases = {args.only: cases[args.only]}
    print(f"load average {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}, "
          f"{os.cpu_count()} cores, jax {jax.__version__}, float32, TRT + body force, "
          f"medians of {args.repeats}")
    print("| lattice | grid | steps | BW [GB/s] | bound [MLUPS] | xla [MLUPS] | native "
          "[MLUPS] | native, scan_steps [MLUPS] | native / bound | native / xla | "
          "grad/fwd xla | grad/fwd native |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, shape in cases.items():
        lattice = get_lattice(name)
        cells = int(np.prod(shape))
        steps = 20 if name == "D2Q9" else 10
        bound_run, bound_bytes = bandwidth_run(lattice.q * cells)
        grad_shape = shape if args.quick else GRADIENT_GRIDS.get(name, shape)
        xla_fwd, _, xla_grad = lattice_programs(name, shape, steps, "xla")
        nat_fwd, nat_plain, nat_grad = lattice_programs(name, shape, steps, "native")
        programs = {"bound": bound_run, "xla": xla_fwd, "native": nat_fwd,
                    "native_plain": nat_plain}
        if grad_shape != shape:
            programs["xla_grad_fwd"], _, xla_grad = lattice_programs(name, grad_shape, steps,
                                                                     "xla")
            programs["native_grad_fwd"], _, nat_grad = lattice_programs(name, grad_shape,
                                                                        steps, "native")
        programs.update(xla_grad=xla_grad, native_grad=nat_grad)
        t = medians(programs, args.repeats)
        xla_base = t.get("xla_grad_fwd", t["xla"])
        native_base = t.get("native_grad_fwd", t["native"])
        bw = bound_bytes / t["bound"]
        bound = bw / (2 * lattice.q * 4) / 1e6
        xla, ours = cells * steps / t["xla"] / 1e6, cells * steps / t["native"] / 1e6
        plain = cells * steps / t["native_plain"] / 1e6
        print(f"| {name} | {'x'.join(map(str, shape))} | {steps} | {bw / 1e9:.1f} | "
              f"{bound:.0f} | {xla:.1f} | {ours:.1f} | {plain:.1f} | "
              f"{100 * ours / bound:.0f} % | "
              f"{ours / xla:.1f}x | {t['xla_grad'] / xla_base:.2f} | "
              f"{t['native_grad'] / native_base:.2f} |", flush=True)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
