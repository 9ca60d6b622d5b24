"""The metrics rollout as compiled C on the CPU: `sim.executor = "native"`.

XLA:CPU runs a batch-30 closed-loop step in tens of microseconds, almost all of it per-operation
overhead: the arithmetic of a step is a few microseconds. Here the project's own single-rollout
function (`rollout.rollout_metrics` for one gains vector and one scenario, chain backend) is traced
to a jaxpr, emitted as C by `jaxpr_to_c` (one C value per array element, the time loop a C loop),
compiled once with the system C compiler and cached by a hash of the source. The laws stay defined
once (controllers.py, chain.py, plant.py, rollout.py); the C is an artefact of them. An Engine's
rollouts are found again in a second run without being traced (0.2-0.3 s each): by a key over the
package's code, the library versions, the engine's resolved config, the compiled MuJoCo model and
the rest the jaxpr comes from (`build`'s source, `_source_key`); any other objects are traced.

One C call advances W rollouts in the lanes of the host's vector registers (W = 8 in float64 with
AVX-512), their transcendentals through glibc's libmvec; groups of W run over OpenMP threads. The
call enters a compiled CPU program as an XLA FFI custom call (`host_ffi`: the program holds no
Python object, so JAX's persistent cache stores it and a second run does not compile it again),
elsewhere (a GPU program, no FFI header) through `jax.pure_callback`; either way the search (one
compiled loop) uses it like any executor. No -ffast-math: NaN and Inf keep their meaning
(divergence detection relies on them). The emitted C and the shared object are kept in cache_dir().

Public API
----------
make_metrics_fn(plant, controller, task, cfg)   (gains (B,), scenarios (B,)) -> Metrics (B,)
make_trajectory_fn(plant, controller, task, cfg)  (gains, scenario) -> Trajectory of one rollout
build(plant, controller, task, dtype, lanes=None)  the compiled rollout (NativeFunction)
load(closed_jaxpr, lanes=None)                  any supported jaxpr compiled (NativeFunction)
lanes_for(dtype, lanes=None, rollouts=None)     rollouts a vector call runs (0: scalar C)
compiler()                                      the C compiler command, or ConfigError
toolchain_works()                               whether it builds an OpenMP shared object here
cache_dir()                                     where sources and shared objects are kept
stop_builds()                                   kill the C builds in flight (at exit, on Ctrl-C)
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import host_ffi, jaxpr_to_c
from ._platform import host_cores
from .cache import writable_dir
from .config import Config, ConfigError
from .controllers import Controller
from .closed_loop import rollout_metrics, rollout_trajectory
from .plant import complete_scenario
from .toolchain import CFLAGS, _toolchain_id, cache_dir, compile_c, compiler, stop_builds, toolchain_works
from .types import Metrics, Scenario, Task, Trajectory

SYMBOL = "alssa_rollout"
TAKES_SOURCE = True     # make_*_fn(..., source=): an Engine's objects are found again without a trace
# The rollouts are C on the host CPU, so an Engine runs the programs around them there on any host
# (Engine.placement): on a GPU host too they are CPU programs that call the C through an FFI call
# (which JAX's cache stores), not GPU programs with a Python callback and two copies a call.
RUNS_ON_HOST_CPU = True
# XLA options for the programs around this executor's rollouts (the search loop, the evaluation
# wrappers): all their arithmetic is the optimiser's update and packing, the rollouts are the C, so
# LLVM's optimisation buys nothing there. The paper's search program compiled in 0.24 s against
# 3.1 s, and ran 11.16 s against 11.12 s with the same result (2-core AMD EPYC).
COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


@dataclass(eq=False)
class NativeFunction:
    """A compiled jaxpr: call(packed (..., n_in)) -> (..., n_out) in the packed dtype, row by row."""
    lib: Any
    n_in: int
    n_out: int
    dtype: np.dtype
    path: Path
    compile_seconds: float      # 0.0 when the shared object came from the cache
    lanes: int                  # rows a vector call runs (0: scalar C)
    threads: int = 0            # OpenMP threads a call uses; 0: all cores (OMP_NUM_THREADS)
    out_shape: Any = None       # build(): one rollout's outputs as a pytree of ShapeDtypeStruct

    def __call__(self, packed: np.ndarray) -> np.ndarray:
        packed = np.ascontiguousarray(packed, dtype=self.dtype)
        lead = packed.shape[:-1]
        rows = packed.reshape(-1, self.n_in)
        out = np.empty((rows.shape[0], self.n_out), self.dtype)
        self.lib.alssa_rollout(rows.shape[0], rows.ctypes.data, out.ctypes.data, int(self.threads))
        return out.reshape(*lead, self.n_out)


ROLLOUTS = {"metrics": rollout_metrics, "trajectory": rollout_trajectory}


def _example(controller: Controller, dtype, make=jnp.zeros):
    """One rollout's (gains, Scenario) with every Scenario field given (the traced inputs)."""
    gains = controller.gains_type(*(make((), dtype) for _ in controller.gain_names))
    scalars = {f: make((), dtype) for f in Scenario._fields[2:]}
    return gains, Scenario(make((6,), dtype), make((6,), dtype), **scalars)


def trace(plant, controller: Controller, task: Task, dtype, kind: str = "metrics", *,
          return_shape: bool = False):
    """The closed jaxpr of one rollout (ROLLOUTS[kind]): (gains, scenario) leaves -> output leaves;
    with return_shape, (closed jaxpr, the outputs' pytree of ShapeDtypeStruct) from one trace."""
    rollout = functools.partial(ROLLOUTS[kind], plant, controller, task)
    with jax.enable_x64(np.dtype(dtype) == np.float64):   # trace in the rollout's own precision
        return jax.make_jaxpr(rollout, return_shape=return_shape)(*_example(controller, dtype))


_BUILT: dict[tuple, NativeFunction] = {}


# The microseconds of one round (every vector call of a step, one a core), by (precision, lanes):
# the model of the lanes choice (lanes_for), of auto's GPU-host choice and of alssa-tune's estimate.
# The paper's search (5e6 steps of 30 rollouts): 8 float32 lanes 11.2 s in two rounds on the 2-core
# AMD EPYC (paper-cpu-auto/), 16 lanes 7.3 s in one on the 2-core Intel Xeon (AVX-512; float64 8
# lanes 14.8 s in two), float64 4 lanes 26.1 s in four on the EPYC (measured once, no record); at 4
# float32 / 2 float64 lanes and scalar (ALSSA_JAX_NATIVE_LANES) 1.2-1.5 us
# (rollouts-native-lanes*-cpu.json and one float64 run, EPYC). On the 16-core Xeon of the H100 host
# (AVX-512) a round of 30 rollouts took 2.96 us at 16 float32 lanes, 1.43 at 8, 1.45 at 4 and 1.79
# in scalar C (rollouts-native-lanes*-gpu.json): a narrower call is shorter where the cores are there.
ROUND_US = {("float32", 16): 1.46, ("float64", 8): 1.48, ("float32", 8): 1.12,
            ("float64", 4): 1.3, ("float32", 4): 1.25, ("float64", 2): 1.34,
            ("float32", 0): 1.2, ("float64", 0): 1.49}
ROUND_US_OTHER = 1.5     # a (precision, lanes) the table lacks


def rounds(rollouts: int, lanes: int, cores: int) -> int:
    """Rounds a step of `rollouts` takes: its vector calls of `lanes` (0: scalar rollouts, one a
    call) over `cores`."""
    return math.ceil(math.ceil(rollouts / max(lanes, 1)) / max(cores, 1))


def step_us(precision: str, rollouts: int, lanes: int, cores: int) -> float:
    """The model's microseconds of one step of `rollouts` (ROUND_US)."""
    return rounds(rollouts, lanes, cores) * ROUND_US.get((precision, lanes), ROUND_US_OTHER)


def lanes_for(dtype, lanes: int | None = None, *, rollouts: int | None = None,
              cores: int | None = None) -> int:
    """Rollouts a vector call runs (0 = scalar C, one a call): lanes, else $ALSSA_JAX_NATIVE_LANES,
    else for `rollouts` a step on `cores` (default: this process's) the width whose step the model
    makes shortest (step_us; one vector register's worth, or a half, a quarter, or scalar C: 30
    rollouts on 16 AVX-512 cores take 8 float32 lanes, on 2 cores 16), else one register's worth
    on this host (jaxpr_to_c.default_lanes)."""
    if lanes is None:
        env = os.environ.get("ALSSA_JAX_NATIVE_LANES", "").strip()
        if env:
            try:
                lanes = int(env)
            except ValueError:
                raise ConfigError(f"ALSSA_JAX_NATIVE_LANES: an integer >= 0, got {env!r}") from None
    if lanes is None:
        lanes = jaxpr_to_c.default_lanes(dtype)
        if rollouts is not None and lanes:
            precision = "float64" if np.dtype(dtype) == np.float64 else "float32"
            cores = host_cores() if cores is None else cores
            widths = [lanes >> k for k in range(3) if lanes >> k >= 2] + [0]
            lanes = min(widths, key=lambda w: step_us(precision, rollouts, w, cores))  # ties: wider
    if lanes < 0 or lanes & (lanes - 1):
        raise ConfigError(f"native lanes: 0 or a power of two, got {lanes}")
    return lanes


def build(plant, controller: Controller, task: Task, dtype, *, lanes: int | None = None,
          kind: str = "metrics", source: str | None = None) -> NativeFunction:
    """The compiled C rollout (ROLLOUTS[kind]) of `controller` on `plant` (chain backend); memoised.

    source: what plant, controller and task were built from, exactly (an Engine's resolved
    config: `Engine.source`), or None. Given, a second run finds its shared object by a key over
    it and everything else the rollout's jaxpr comes from (`_source_key`) without tracing the
    rollout (0.2-0.3 s each on a 2-core CPU); None: traced, as for any other objects."""
    dtype = np.dtype(dtype)
    lanes = lanes_for(dtype, lanes)
    key = (plant, controller, task, dtype, lanes, kind)
    if key not in _BUILT:
        if plant.backend.name != "chain":
            raise ConfigError(f"sim.executor = 'native' needs sim.backend = 'chain', got "
                              f"{plant.backend.name!r} (the MJX pipeline has gathers the C emitter "
                              f"does not translate)")
        index = None
        if source is not None and _package_hash() is not None:
            found_by = _source_key(source, plant, controller, dtype, lanes, kind)
            index = writable_dir("native-index") / f"src-{found_by}.json"
        native = None if index is None else _from_index(index, kind, lanes)
        if native is None:
            closed, out_shape = trace(plant, controller, task, dtype, kind, return_shape=True)
            native = load(closed, lanes=lanes)
            native.out_shape = out_shape
            if index is not None:
                _write_index(index, native)
        _BUILT[key] = native
    return _BUILT[key]


# The outputs' types by kind (rollout_metrics -> Metrics, rollout_trajectory -> Trajectory): an
# index entry records the leaves, and is used only if they rebuild exactly the recorded tree.
OUTPUT_TYPES = {"metrics": Metrics, "trajectory": Trajectory}
# JAX options that change what a trace gives (x64 is set by `trace` itself; recorded anyway)
TRACE_OPTIONS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
                 "jax_numpy_dtype_promotion", "jax_dynamic_shapes")


def _hash_tree(root: Path) -> str | None:
    """sha256 of every .py file below root, each with its relative path; None if there is none
    or one cannot be read."""
    h = hashlib.sha256()
    paths = sorted(root.rglob("*.py"))
    try:
        for path in paths:
            h.update(f"{path.relative_to(root).as_posix()}\0".encode())
            h.update(path.read_bytes())
            h.update(b"\0")
    except OSError:
        return None
    return h.hexdigest() if paths else None


@functools.lru_cache(maxsize=None)
def _package_hash() -> str | None:
    """_hash_tree of this package (read once a process): the code a rollout's jaxpr and its C
    come from; None (no sources to hash, e.g. an install without .py files: every build then
    traces)."""
    return _hash_tree(Path(__file__).resolve().parent)


def _model_hash(mj_model) -> str:
    """sha256 of the compiled MuJoCo model (its MJB bytes: every size, parameter and option)."""
    import mujoco

    buffer = np.zeros(mujoco.mj_sizeModel(mj_model), np.uint8)
    mujoco.mj_saveModel(mj_model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def _source_key(source: str, plant, controller: Controller, dtype, lanes: int, kind: str) -> str:
    """A hash of everything a rollout's jaxpr and C come from: this package's code, the versions
    of Python and of the libraries that trace, emit and build it, `source` (what the engine's
    objects were built from), the compiled MuJoCo model, the controller, precision, lanes, kind,
    the platform traced for, JAX's tracing options, chain.STACK (the package's one module-level
    setting read while tracing) and the C toolchain."""
    import jaxlib
    import ml_dtypes
    import mujoco

    from . import chain
    from ._platform import trace_platform

    parts = [str(_package_hash()), sys.version, f"jax {jax.__version__}", f"jaxlib {jaxlib.__version__}",
             f"numpy {np.__version__}", f"mujoco {mujoco.__version__}",
             f"ml_dtypes {ml_dtypes.__version__}", source, _model_hash(plant.mj_model),
             controller.name, str(np.dtype(dtype)), str(lanes), kind, trace_platform(),
             _toolchain_id(compiler()), f"chain.STACK={chain.STACK}",   # the one module-level knob
             *(f"{name}={getattr(jax.config, name, None)}" for name in TRACE_OPTIONS)]
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _write_index(index: Path, native: NativeFunction) -> None:
    """Record native's shared object and shapes under `index` (atomically; failures ignored)."""
    leaves, tree = jax.tree_util.tree_flatten(native.out_shape)
    entry = {"so": native.path.name, "n_in": native.n_in, "n_out": native.n_out,
             "dtype": str(native.dtype), "tree": str(tree),
             "outputs": [[list(leaf.shape), str(np.dtype(leaf.dtype))] for leaf in leaves]}
    _write_index_file(index, json.dumps(entry))


def _from_index(index: Path, kind: str, lanes: int) -> NativeFunction | None:
    """The NativeFunction an index entry records, loaded; None if there is none, or it is
    unreadable, or its shared object is gone, or its outputs do not rebuild its recorded tree."""
    try:
        entry = json.loads(index.read_text())
        so = _cached_so(entry["so"])
        if so is None:
            return None
        leaves = [jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype)) for shape, dtype in entry["outputs"]]
        out_type = OUTPUT_TYPES[kind]
        if len(leaves) != len(out_type._fields):
            return None
        out_shape = out_type(*leaves)
        if str(jax.tree_util.tree_structure(out_shape)) != entry["tree"]:
            return None
        n_in, n_out, dtype = int(entry["n_in"]), int(entry["n_out"]), np.dtype(entry["dtype"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    lib = _open(so)
    return NativeFunction(lib, n_in, n_out, dtype, so, 0.0, lanes, out_shape=out_shape)


def _open(path: Path):
    """The shared object at path, with alssa_rollout's signature declared."""
    lib = ctypes.CDLL(str(path))
    lib.alssa_rollout.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
    lib.alssa_rollout.restype = None
    return lib


def _jaxpr_key(closed_jaxpr, lanes: int) -> str:
    """A hash of what decides the emitted C: the jaxpr's text and constants, lanes, the
    emitter's own source and the toolchain (so a second run need not emit the C to find it)."""
    h = hashlib.sha256()
    for part in (_toolchain_id(compiler()), Path(jaxpr_to_c.__file__).read_text(), str(lanes),
                 str(closed_jaxpr)):
        h.update(part.encode())
    for const in closed_jaxpr.consts:
        arr = np.asarray(const)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.hexdigest()[:32]


def _compile_jaxpr(closed_jaxpr, lanes: int) -> tuple[Path, float]:
    """compile_c of closed_jaxpr's C, found without emitting it when an earlier run recorded
    which shared object it became (cache_root()/native-index/<jaxpr key>: the .so's name)."""
    index = writable_dir("native-index") / _jaxpr_key(closed_jaxpr, lanes)
    try:
        so = _cached_so(index.read_text().strip())
        if so is not None:
            return so, 0.0
    except OSError:
        pass
    path, seconds = compile_c(jaxpr_to_c.emit_c(closed_jaxpr, SYMBOL, lanes=lanes))
    _write_index_file(index, path.name)
    return path, seconds


def _cached_so(name: str) -> Path | None:
    """cache_dir()/name if it is a rollout's shared object there (a bare file name), else None
    (an index entry's target, checked before it is loaded)."""
    so = cache_dir() / name
    return (so if so.name == name and name.startswith("rollout-") and so.suffix == ".so"
            and so.is_file() else None)


def _write_index_file(index: Path, text: str) -> None:
    """text into the index file, atomically (a temporary beside it, renamed); failures ignored:
    the index only saves time."""
    try:
        tmp = index.with_name(f".{index.name}.{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, index)
    except OSError:
        pass


def load(closed_jaxpr, *, lanes: int | None = None) -> NativeFunction:
    """closed_jaxpr emitted as C, compiled (or found in the cache) and loaded; lanes: lanes_for."""
    lanes = lanes_for(jaxpr_to_c.packed_dtype(closed_jaxpr), lanes)
    path, seconds = _compile_jaxpr(closed_jaxpr, lanes)
    lib = _open(path)
    n_in, n_out = jaxpr_to_c.row_sizes(closed_jaxpr)
    return NativeFunction(lib, n_in, n_out, jaxpr_to_c.packed_dtype(closed_jaxpr), path, seconds,
                          lanes)


def make_metrics_fn(plant, controller: Controller, task: Task, cfg: Config, *, mesh=None,
                    source: str | None = None):
    """The batched metrics rollout of `controller` as one call into compiled C.

    Returns fn(gains, scenarios) -> rollout.Metrics, with a gains pytree of (B,) leaves and a
    batched Scenario (B,), like `jax.vmap(rollout_metrics)`; usable inside jit / scan.
    source: see `build` (an Engine passes its own).
    """
    return _callback_fn(plant, controller, task, cfg, "metrics", batched=True, source=source,
                        rollouts=cfg.rollouts_per_iteration())


def make_trajectory_fn(plant, controller: Controller, task: Task, cfg: Config, *,
                       source: str | None = None):
    """One rollout's full trajectory in compiled C (scalar C, one rollout a call).

    Returns fn(gains, scenario) -> rollout.Trajectory, like `rollout_trajectory`, for one gains
    pytree of () leaves and one Scenario; usable inside jit. source: see `build`.
    """
    return _callback_fn(plant, controller, task, cfg, "trajectory", batched=False, lanes=0,
                        source=source)


def _callback_fn(plant, controller, task, cfg, kind: str, *, batched: bool, lanes: int | None = None,
                 source: str | None = None, rollouts: int | None = None):
    dtype = np.dtype(np.float64 if cfg.sim.precision == "float64" else np.float32)
    first = build(plant, controller, task, dtype, lanes=lanes_for(dtype, lanes, rollouts=rollouts),
                  kind=kind, source=source)
    out_leaves, out_tree = jax.tree_util.tree_flatten(first.out_shape)   # traced once, by build
    in_shapes = [x.shape for x in jax.tree_util.tree_leaves(_example(controller, dtype, jax.ShapeDtypeStruct))]

    def fn(gains, scenarios):
        scenarios = complete_scenario(plant, scenarios)
        leaves = [jnp.asarray(x, dtype) for x in jax.tree_util.tree_leaves((gains, scenarios))]
        if len(leaves) != len(in_shapes):
            raise ValueError(f"native rollout: {len(leaves)} gain and scenario arrays, expected "
                             f"{len(in_shapes)} ({controller.name}'s gains and a Scenario)")
        if not batched:
            leaves = [x[None] for x in leaves]
        batch = leaves[0].shape[0]
        width = lanes_for(dtype, lanes, rollouts=batch)   # another batch than the config's may differ
        native = first if width == first.lanes else build(plant, controller, task, dtype, lanes=width,
                                                          kind=kind, source=source)
        packed = jnp.concatenate([jnp.broadcast_to(x, (batch, *shape)).reshape(batch, -1)
                                  for x, shape in zip(leaves, in_shapes)], axis=1)
        pointer = ctypes.cast(native.lib[SYMBOL], ctypes.c_void_p).value
        call = host_ffi.rollout_fn(native.path.stem, pointer, native.lib, threads=native.threads,
                                   n_out=native.n_out)
        if call is not None:             # a CPU program: an FFI call, so the program can be cached
            out = call(packed)
        else:
            out = jax.pure_callback(native, jax.ShapeDtypeStruct((batch, native.n_out), native.dtype),
                                    packed, vmap_method="broadcast_all")
        fields, offset = [], 0
        for leaf in out_leaves:
            size = int(np.prod(leaf.shape, dtype=int))
            col = out[:, offset:offset + size].reshape(batch, *leaf.shape)
            col = col > 0.5 if leaf.dtype == np.bool_ else col.astype(leaf.dtype)
            fields.append(col if batched else col[0])
            offset += size
        return jax.tree_util.tree_unflatten(out_tree, fields)

    return fn


__all__ = ["make_metrics_fn", "make_trajectory_fn", "build", "load", "lanes_for", "rounds", "step_us",
           "ROUND_US", "compile_c",
           "COMPILER_OPTIONS", "compiler", "cache_dir", "trace", "NativeFunction", "CFLAGS", "ROLLOUTS",
           "stop_builds"]
