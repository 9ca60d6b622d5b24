"""Compiling the GPU's programs on a host without a GPU ("compile-only", deviceless XLA:GPU).

    pip install "jax[cuda12]==<this jax's version>"     # XLA:GPU's compiler and ptxas; no GPU needed

XLA can build CUDA executables for a described device (a GpuTargetConfigProto, benchmarks/gpu_targets/)
through a compile-only topology (jax.experimental.topologies). What comes out is the optimised HLO,
the PTX of every kernel and the compile time on this host; nothing runs, so no timing of the GPU's
own. Autotuning needs a device and is skipped, which can only change gemm and Triton-gemm choices
(the rollouts have none). The XLA is this host's jaxlib's, which may differ from a GPU machine's.

use_compile_only_platform() before JAX starts: keep JAX off the (absent) CUDA driver
prepare(argv)               the same, if argv has --target
target_device(name)         the compile-only device for "h100" or a .txtpb path (TargetError: one line)
on_device(tree, device)     ShapeDtypeStructs of tree's arrays placed on that device
compile_for(traced, ...)    lower for CUDA and compile; seconds, and per-kernel ptxas registers/spills
                            (and, for the rollout kernel, its time-step loop's SASS with cuobjdump)
sass_loop_profile(sass)     instruction counts of a SASS listing's time-step loop (kernel_sass.py too)
"""

from __future__ import annotations

import collections
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGETS = {"h100": Path(__file__).with_name("gpu_targets") / "h100_sxm.txtpb"}


class TargetError(ValueError):
    """A --target that names no device description, or no compile-only compiler here."""


def use_compile_only_platform() -> None:
    """JAX_PLATFORMS=cpu (unless set), so that the CUDA plugin registers its compiler without
    looking for a driver. Call before JAX is imported."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def prepare(argv=None) -> bool:
    """use_compile_only_platform() if argv asks for --target. True if asked."""
    argv = sys.argv[1:] if argv is None else argv
    wanted = any(a == "--target" or a.startswith("--target=") for a in argv)
    if wanted:
        use_compile_only_platform()
    return wanted


def target_device(name: str):
    """The compile-only CUDA device described by TARGETS[name] or by the .txtpb file `name`."""
    path = TARGETS.get(name, Path(name))
    if not path.is_file():
        raise TargetError(f"--target: {name!r} is neither one of {', '.join(TARGETS)} nor a .txtpb file")
    import jax
    from jax.experimental import topologies

    try:
        topology = topologies.get_topology_desc(platform="cuda", target_config=path.read_text(),
                                                topology="1x1x1")
    except Exception as exc:   # no CUDA plugin, or a bad description: one line, exit 2
        raise TargetError(f"--target {name}: no compile-only CUDA compiler here ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:160]}); install it with pip install "
                         f"'jax[cuda12]=={jax.__version__}' (no GPU needed)") from None
    # a compile-only executable cannot be stored in (or read from) the persistent cache
    jax.config.update("jax_enable_compilation_cache", False)
    return topology.devices[0]


def on_device(tree, device):
    """ShapeDtypeStructs of tree's leaves (arrays or numbers), each on `device`."""
    import jax
    import numpy as np

    sharding = jax.sharding.SingleDeviceSharding(device)
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype if not hasattr(x, "dtype")
                                       else x.dtype, sharding=sharding), tree)


def _cuda_tool(name: str, package: str, *parts: str) -> str | None:
    """The path of CUDA tool `name`: on PATH, else inside the pip package `package` (parts: the
    folders below it), else None."""
    found = shutil.which(name)
    if found:
        return found
    try:
        module = __import__(package, fromlist=["_"])
    except ImportError:
        return None
    candidate = Path(list(module.__path__)[0]).joinpath(*parts, name)
    return str(candidate) if candidate.is_file() else None


def sass_loop_profile(sass: str) -> dict | None:
    """Instruction counts of the longest backward branch's body (the time-step loop) in a SASS
    listing (cuobjdump -sass); None if it has no loop."""
    ins = [(int(a, 16), t.strip()) for a, t in re.findall(r"/\*([0-9a-f]{4,})\*/\s+([^;]*);", sass)]
    loops = [(addr - int(m.group(1), 16), int(m.group(1), 16), addr) for addr, text in ins
             if (m := re.search(r"BRA 0x([0-9a-f]+)", text)) and int(m.group(1), 16) < addr]
    if not loops:
        return None
    _, start, end = max(loops)
    body = [t for a, t in ins if start <= a <= end]
    ops = collections.Counter(re.sub(r"^@!?U?P\w+\s+", "", t).split()[0].split(".")[0] for t in body)
    return {"loop_instructions": len(body),
            "loop_local_memory_ops": ops["LDL"] + ops["STL"],
            "loop_opcodes": dict(ops.most_common(12)),
            "kernel_instructions": len(ins)}


def ptxas_stats(ptx_dir: Path, arch: str = "sm_90a", sass_for: str = "fused_rollout") -> list[dict] | None:
    """Registers and spill bytes of every kernel in ptx_dir/*.ptx (ptxas -v), None without ptxas;
    for the kernels whose name starts with `sass_for`, the time-step loop's SASS too (needs
    cuobjdump, e.g. the pip Triton's)."""
    ptxas = _cuda_tool("ptxas", "nvidia.cuda_nvcc", "bin")
    cuobjdump = _cuda_tool("cuobjdump", "triton", "backends", "nvidia", "bin")
    if ptxas is None:
        return None
    rows = []
    for ptx in sorted(ptx_dir.glob("*.ptx")):
        text = ptx.read_text(errors="replace")
        target = re.search(r"^\.target\s+(\w+)", text, re.M)
        cubin = ptx.with_suffix(".cubin")
        out = subprocess.run([ptxas, f"-arch={target.group(1) if target else arch}", "-v", str(ptx),
                              "-o", str(cubin)], capture_output=True, text=True).stderr
        sass = None
        if cuobjdump and re.search(rf"\.entry\s+{sass_for}", text) and cubin.is_file():
            sass = subprocess.run([cuobjdump, "-sass", str(cubin)], capture_output=True, text=True).stdout
        current = None
        for line in out.splitlines():
            if m := re.search(r"Compiling entry function '(\w+)'", line):
                current = {"kernel": m.group(1), "file": ptx.name}
                rows.append(current)
            elif current is not None and (m := re.search(
                    r"(\d+) bytes stack frame, (\d+) bytes spill stores, (\d+) bytes spill loads", line)):
                current.update(stack_bytes=int(m.group(1)), spill_store_bytes=int(m.group(2)),
                               spill_load_bytes=int(m.group(3)))
            elif current is not None and (m := re.search(r"Used (\d+) registers", line)):
                current["registers"] = int(m.group(1))
        if sass is not None and current is not None and (loop := sass_loop_profile(sass)):
            current.update(loop)
    return rows


def compile_for(traced, *, ptx: bool = True) -> dict:
    """Lower a jax.stages.Traced (traced on a compile-only device) for CUDA and compile it.

    Returns {"lowered", "compiled", "lower_s", "compile_s", "kernels" (ptxas rows or None)}.
    """
    t0 = time.perf_counter()
    lowered = traced.lower(lowering_platforms=("cuda",))
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as dump:
        options = {"xla_dump_to": dump} if ptx else {}
        compiled = lowered.compile(compiler_options=options)
        t2 = time.perf_counter()
        kernels = ptxas_stats(Path(dump)) if ptx else None
    return {"lowered": lowered, "compiled": compiled, "lower_s": t1 - t0, "compile_s": t2 - t1,
            "kernels": kernels}


def kernel_summary(kernels: list[dict] | None) -> dict:
    """Counts and totals of ptxas rows: kernels, the most registers, spill bytes in all."""
    if not kernels:
        return {}
    summary = {"ptx_kernels": len(kernels), "max_registers": max(k.get("registers", 0) for k in kernels),
               "spill_store_bytes": sum(k.get("spill_store_bytes", 0) for k in kernels),
               "spill_load_bytes": sum(k.get("spill_load_bytes", 0) for k in kernels),
               "kernels_spilling": sum(1 for k in kernels if k.get("spill_store_bytes", 0))}
    rollout = [k for k in kernels if "loop_instructions" in k]
    if rollout:     # the rollout kernel's own (Triton) build and its time-step loop
        k = rollout[0]
        summary.update(rollout_kernel=k["kernel"], rollout_registers=k.get("registers"),
                       rollout_spill_store_bytes=k.get("spill_store_bytes"),
                       loop_instructions=k["loop_instructions"],
                       loop_local_memory_ops=k["loop_local_memory_ops"], loop_opcodes=k["loop_opcodes"])
    return summary


def triton_ir_of(lower) -> str:
    """The Triton IR (text) of the one Pallas kernel that `lower()` lowers for CUDA."""
    from jax._src.pallas.triton import pallas_call_registration as registration

    captured = []
    original = registration.lowering.lower_jaxpr_to_triton_module

    def capture(*args, **kwargs):
        result = original(*args, **kwargs)
        captured.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    registration.lowering.lower_jaxpr_to_triton_module = capture
    try:
        lower()
    finally:
        registration.lowering.lower_jaxpr_to_triton_module = original
    (text,) = captured
    return text


def triton_compile(ttir: str, arch: int = 90) -> dict:
    """Triton IR compiled by the pip Triton for sm_<arch> on a fresh cache (a cold compile, as on
    a fresh GPU host): {"compile_s", "ptxas" (ptxas -v's report), "sass" (cuobjdump -sass)}."""
    import triton
    from triton.backends.compiler import GPUTarget

    bin_dir = Path(triton.__file__).parent / "backends" / "nvidia" / "bin"
    with tempfile.TemporaryDirectory() as tmp:
        previous_cache = os.environ.get("TRITON_CACHE_DIR")
        os.environ["TRITON_CACHE_DIR"] = tmp
        src = Path(tmp) / "kernel.ttir"
        src.write_text(ttir)
        t0 = time.perf_counter()
        try:
            kernel = triton.compile(str(src), target=GPUTarget("cuda", arch, 32),
                                    options=dict(num_warps=1, num_stages=1))
        finally:
            os.environ.pop("TRITON_CACHE_DIR")
            if previous_cache is not None:
                os.environ["TRITON_CACHE_DIR"] = previous_cache
        compile_s = time.perf_counter() - t0
        ptx, cubin = Path(tmp) / "k.ptx", Path(tmp) / "k.cubin"
        ptx.write_text(kernel.asm["ptx"])
        cubin.write_bytes(kernel.asm["cubin"])
        info = subprocess.run([str(bin_dir / "ptxas"), "-v", f"--gpu-name=sm_{arch}a", str(ptx),
                               "-o", str(Path(tmp) / "v.cubin")],
                              capture_output=True, text=True, check=True).stderr
        sass = subprocess.run([str(bin_dir / "cuobjdump"), "-sass", str(cubin)],
                              capture_output=True, text=True, check=True).stdout
    return {"compile_s": compile_s, "ptxas": info, "sass": sass, "triton": triton.__version__}
