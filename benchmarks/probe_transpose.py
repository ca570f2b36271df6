"""How much of reverse mode is the transpose itself: linearize and transpose timed apart.

For the default 2D immersed collapse (configs/immersed_water.toml), the runout after
`--steps` lattice steps as a function of (mu_p, eta_f), with the given checkpointing:

- forward: the jitted objective;
- linearize: `jax.vjp` of it, jitted, returning the pullback, i.e. the forward pass that
  stores every residual the transpose will read (with checkpointing, only those it keeps);
- transpose: the jitted pullback applied to 1, reading those residuals (with checkpointing,
  this also recomputes what was not kept);
- value_and_grad: both in one program, as `granjax fit` runs it.

With a plain scan (`--segment none`) nothing is recomputed, so `transpose / forward` is what
XLA's transposed step costs by itself: a lower bound on reverse / forward for any
checkpointing schedule, since every schedule runs at least one forward pass too.

    .venv/bin/python benchmarks/probe_transpose.py --steps 30 --segment none
    .venv/bin/python benchmarks/probe_transpose.py --steps 100 --segment 10x1
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from bench_gradient import CONFIG, NAMES, _segment, _variant  # noqa: E402

from granjax.inverse import get_parameter, make_forward, named_objective  # noqa: E402


def _time(fn, *args) -> float:
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--segment", default="none", help="none (plain scan), N or AxB")
    ap.add_argument("--repeats", type=int, default=5, help="alternating rounds")
    args = ap.parse_args()
    segment = None if args.segment == "none" else _segment(args.segment)
    model = _variant(make_forward(CONFIG), args.steps, "none" if segment is None else "nested",
                     segment, frames=1)
    theta = jnp.asarray([float(get_parameter(model.params, k, units=model.units))
                         for k in NAMES], jnp.float32)
    objective = named_objective(model, NAMES, "runout")
    forward = jax.jit(objective)
    linearize = jax.jit(lambda t: jax.vjp(objective, t)[1])
    transpose = jax.jit(lambda pullback: pullback(jnp.ones((), theta.dtype))[0])
    value_and_grad = jax.jit(jax.value_and_grad(objective))

    pullback = linearize(theta)
    split, fused = transpose(pullback), value_and_grad(theta)[1]
    jax.block_until_ready((split, fused, forward(theta)))
    print(f"gradient (mu_p, eta_f): split {[f'{g:.5g}' for g in split]}, "
          f"fused {[f'{g:.5g}' for g in fused]}")
    times: dict[str, list[float]] = {k: [] for k in ("forward", "linearize", "transpose",
                                                     "value_and_grad")}
    for _ in range(args.repeats):                  # alternating: the box drifts by +-30 %
        times["forward"].append(_time(forward, theta))
        times["linearize"].append(_time(linearize, theta))
        times["transpose"].append(_time(transpose, pullback))
        times["value_and_grad"].append(_time(value_and_grad, theta))
    median = {k: statistics.median(v) for k, v in times.items()}
    base = median["forward"]
    print(f"{args.steps} steps, segment {segment}: forward {base / args.steps * 1e3:.2f} ms "
          f"per lattice step (median of {args.repeats})")
    for key in ("linearize", "transpose", "value_and_grad"):
        print(f"  {key:15s} {median[key]:.3f} s = {median[key] / base:.2f} x forward")


if __name__ == "__main__":
    main()
