"""What each float32 elementary function costs in the GPU kernel, by `sim.kernel_math`, without a GPU.

    pip install triton==3.5.0          # its compiler and cuobjdump; no GPU needed
    python benchmarks/kernel_math_sass.py [--arch 90] [--repeat 64]

Each function f is applied `--repeat` times in a chain (x <- f(x) * 0.5 + 0.25) inside a Pallas
kernel, accurate (libdevice, as Pallas lowers jnp) and fast (kernel_math.fast_math, the PTX
approximations); the kernel is lowered for CUDA as the GPU run would, compiled by the pip Triton
for sm_<arch>, and its SASS counted. Per call: (instructions - the chain's own) / repeat, its
static count (code that a rare-argument path adds is counted though it seldom runs). Writes
benchmarks/results/kernel-math-sass-<platform>.json.
"""

from __future__ import annotations

import argparse
import re
import sys

import alssa_jax  # noqa: F401  (XLA flags before JAX starts)
import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from alssa_jax._platform import abstract_gpu
from alssa_jax.kernel_math import fast_math

from _common import environment, table, write_record
from _gpu_target import triton_compile, triton_ir_of

FUNCTIONS = {   # name -> f(x), x in (-1, 1) after the chain's affine step
    "identity": lambda x: x,
    "exp": jnp.exp,
    "log": lambda x: jnp.log(x + 2.0),
    "tanh": jnp.tanh,
    "sin": jnp.sin,
    "cos": jnp.cos,
    "divide by a literal": lambda x: x / 7.0,
    "divide": lambda x: 1.0 / (x + 2.0),
}


def kernel_ttir(f, repeat: int) -> str:
    def kernel(x_ref, o_ref):
        x = x_ref[...]
        for _ in range(repeat):
            x = f(x) * 0.5 + 0.25
        o_ref[...] = x

    def lower():
        with abstract_gpu():
            fn = pl.pallas_call(kernel, out_shape=jax.ShapeDtypeStruct((32,), jnp.float32),
                                compiler_params=pl_triton.CompilerParams(num_warps=1, num_stages=1))
            jax.jit(fn).trace(jnp.ones(32, jnp.float32)).lower(lowering_platforms=("cuda",))
    return triton_ir_of(lower)


def sass_instructions(ttir: str, arch: int) -> int:
    sass = triton_compile(ttir, arch)["sass"]
    return len(re.findall(r"/\*[0-9a-f]{4,}\*/\s+[^;]*;", sass))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=64)
    args = ap.parse_args()
    try:
        import triton
    except ImportError:
        sys.exit("kernel_math_sass.py needs Triton's compiler: pip install triton==3.5.0")
    base = sass_instructions(kernel_ttir(FUNCTIONS["identity"], args.repeat), args.arch)
    rows = []
    for name, f in FUNCTIONS.items():
        if name == "identity":
            continue
        row = {"function": name, "arch": f"sm_{args.arch}", "triton": triton.__version__,
               "repeat": args.repeat}
        for mode, g in (("accurate", f), ("fast", fast_math(f, native=True))):
            total = sass_instructions(kernel_ttir(g, args.repeat), args.arch)
            row[f"{mode}_per_call"] = round((total - base) / args.repeat, 1)
        rows.append(row)
        print(row, flush=True)
    write_record("kernel-math-sass", {"env": environment(), "chain_instructions": base,
                                      "rows": rows})
    print(table(rows, ["function", "accurate_per_call", "fast_per_call"]))


if __name__ == "__main__":
    main()
