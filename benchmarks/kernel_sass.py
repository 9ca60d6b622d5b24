"""What the one-kernel rollout (sim.backend = "pallas") becomes on a Hopper GPU, without one.

    pip install triton==3.5.0          # its compiler, ptxas and cuobjdump; no GPU needed
    python benchmarks/kernel_sass.py [--precision float32,float64] [--integrator euler]
        [--controller alssa_rbftsm] [--arch 90] [--kernel-lanes 1,8] [--tag lanes]
        [--fixed-scenario] [--kernel-math fast,accurate] [--search-fields]

Lowers the kernel for CUDA (as the GPU run would), compiles its Triton IR with the pip Triton for
sm_<arch>, and reports per precision and kernel variant (sim.kernel_lanes: 1 = a rollout a thread,
8 = a joint a thread; --fixed-scenario: the config's scenario built in, as a nominal search
runs it): Triton compile seconds on this host, registers and spill bytes
per thread (ptxas -v), and the SASS instructions of the time-step loop, by opcode. The GPU's own
XLA bundles another Triton, so its compile time and code can differ. Writes
benchmarks/results/kernel-sass[-<tag>]-<platform>.json.
"""

from __future__ import annotations

import argparse
import itertools
import re
import sys

import alssa_jax  # noqa: E402,F401  (XLA flags before JAX starts)
from alssa_jax.config import Config, SimConfig  # noqa: E402
from alssa_jax.fused_rollout import lower_for_gpu  # noqa: E402
from alssa_jax.objective import ObjectiveWeights, metric_fields  # noqa: E402
from alssa_jax.rollout import Engine  # noqa: E402

from _common import environment, table, write_record  # noqa: E402
from _gpu_target import sass_loop_profile, triton_compile, triton_ir_of  # noqa: E402


def kernel_ttir(precision: str, integrator: str, controller: str, lanes: int = 1,
                fixed: bool = False, math: str = "fast", fields=None, unroll: int = 1) -> str:
    """The kernel's Triton IR (text) as JAX lowers it for CUDA."""
    cfg = Config(sim=SimConfig(horizon=10.0, backend="pallas", precision=precision,
                               integrator=integrator, kernel_lanes=lanes, kernel_math=math,
                               unroll=unroll))
    return triton_ir_of(lambda: lower_for_gpu(Engine(cfg), controller, fixed_scenario=fixed,
                                              fields=fields))


def measure(precision: str, integrator: str, controller: str, arch: int, lanes: int = 1,
            fixed: bool = False, math: str = "fast", search: bool = False) -> dict:
    fields = metric_fields(ObjectiveWeights()) if search else None
    built = triton_compile(kernel_ttir(precision, integrator, controller, lanes, fixed, math,
                                       fields), arch)
    num = lambda pattern: int(re.search(pattern, built["ptxas"]).group(1))
    return {"precision": precision, "integrator": integrator, "controller": controller,
            "kernel_lanes": lanes, "fixed_scenario": fixed, "kernel_math": math,
            "fields": "search" if search else "all",
            "arch": f"sm_{arch}", "triton": built["triton"],
            "triton_compile_s": round(built["compile_s"], 1), "registers": num(r"Used (\d+) registers"),
            "spill_store_bytes": num(r"(\d+) bytes spill stores"),
            "spill_load_bytes": num(r"(\d+) bytes spill loads"), **sass_loop_profile(built["sass"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--precision", default="float32,float64")
    ap.add_argument("--integrator", default="euler", choices=["euler", "rk4"])
    ap.add_argument("--controller", default="alssa_rbftsm")
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--kernel-lanes", default="1", help="sim.kernel_lanes values, e.g. 1,8")
    ap.add_argument("--kernel-math", default="fast", help="sim.kernel_math values, e.g. fast,accurate")
    ap.add_argument("--search-fields", action="store_true",
                    help="also the kernels computing only what the paper's search reads "
                         "(objective.metric_fields: J, divergence, peak torque)")
    ap.add_argument("--tag", default="", help="record name suffix: kernel-sass-<tag>")
    ap.add_argument("--fixed-scenario", action="store_true",
                    help="also the kernels with the scenario built in (a nominal search's)")
    args = ap.parse_args()
    try:
        import triton  # noqa: F401
    except ImportError:
        sys.exit("kernel_sass.py needs Triton's compiler: pip install triton==3.5.0")
    rows = []
    name = "kernel-sass" + (f"-{args.tag}" if args.tag else "")
    variants = itertools.product((int(x) for x in args.kernel_lanes.split(",")),
                                 (False, True) if args.fixed_scenario else (False,),
                                 args.precision.split(","), args.kernel_math.split(","),
                                 (False, True) if args.search_fields else (False,))
    for lanes, fixed, precision, math, search in variants:
        rows.append(measure(precision, args.integrator, args.controller, args.arch, lanes, fixed,
                            math, search))
        print(rows[-1], flush=True)
        write_record(name, {"env": environment(), "rows": rows})
    print(table(rows, ["kernel_lanes", "fixed_scenario", "kernel_math", "fields", "precision", "integrator", "triton_compile_s", "registers",
                       "spill_store_bytes", "loop_instructions", "loop_local_memory_ops"]))


if __name__ == "__main__":
    main()
