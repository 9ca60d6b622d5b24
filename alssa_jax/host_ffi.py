"""Host calls from compiled programs as XLA FFI custom calls, so the program can be cached.

A search calls the host three ways from inside its compiled loop: the compiled C rollout
(`native_rollout`), the stop flag (Ctrl-C) and the progress line. Written as `jax.pure_callback`,
`io_callback` and `jax.debug.callback`, each keeps a Python object in the executable, and JAX's
persistent compilation cache refuses an executable with host callbacks: every run recompiled its
search. Here each is an XLA FFI custom call instead, made by:

- ``rollout_fn(key, pointer, ...)``: packed (B, n_in) -> (B, n_out) through the C function
  ``void alssa_rollout(int64 rows, const void *in, void *out, int threads)``, `key` the name of
  its shared object (a hash of its jaxpr: the same program in a second process finds its copy);
- ``flag_fn(is_set)``: t -> bool, a ctypes callback to `stop.is_set`;
- ``report_fn(fn)``: (t, value) -> None, a ctypes callback to the progress bar per element.

The executable holds only the target names and string keys, which are the same in every process
that builds the same program; the pointers behind the keys live in a table of the small C bridge
below, filled by this process while it traces, before anything runs. The bridge is C against
XLA's C FFI header (`jax.ffi.include_dir()`), built once into the native cache by
`toolchain.compile_c` (about 0.1 s).

On a GPU the flag and the report are FFI calls too (the C rollout is CPU only): CUDA handlers in
the same bridge copy on XLA's stream through the CUDA driver (libcuda.so.1, looked up at run time:
no CUDA header or toolkit is needed to build), checked once a process by a small program on the
first GPU (`_check_cuda`) before any search uses them.

The three return None where the bridge cannot be used: the program is for neither the CPU nor a
CUDA GPU whose check passed (`_platform.trace_platform()`), or is partitioned over several devices
(`sharding.use_devices`), there is no header or C compiler, the build fails, or ALSSA_JAX_NO_FFI=1.
The callers then keep the Python callbacks: the results are the same, only the program is not
cached.
"""

from __future__ import annotations

import ctypes
import hashlib
import itertools
import os
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .toolchain import compile_c

ROLLOUT_TARGET = "alssa_rollout"
FLAG_TARGET = "alssa_flag"
REPORT_TARGET = "alssa_report"

C_SOURCE = r"""
/* alssa_jax host bridge: XLA FFI handlers (C API) that call registered C function pointers. */
#include <stdint.h>
#include <stddef.h>
#include <string.h>
#include <stdlib.h>
#include "xla/ffi/api/c_api.h"

#define SLOTS 65536
typedef struct { char *key; size_t len; void *fn; } slot_t;
static slot_t slots[SLOTS];
static int64_t n_slots = 0;              /* entries below n_slots are complete (release store) */

int alssa_bridge_register(const char *key, void *fn) {   /* under the Python caller's lock */
  size_t len = strlen(key);
  int64_t n = __atomic_load_n(&n_slots, __ATOMIC_ACQUIRE);
  for (int64_t i = 0; i < n; i++)
    if (slots[i].len == len && memcmp(slots[i].key, key, len) == 0) {
      __atomic_store_n(&slots[i].fn, fn, __ATOMIC_RELEASE);
      return 0;
    }
  if (n >= SLOTS) return -1;
  char *copy = malloc(len + 1);
  if (!copy) return -1;
  memcpy(copy, key, len + 1);
  slots[n].key = copy; slots[n].len = len; slots[n].fn = fn;
  __atomic_store_n(&n_slots, n + 1, __ATOMIC_RELEASE);
  return 0;
}

static void *lookup(const XLA_FFI_ByteSpan *key) {
  int64_t n = __atomic_load_n(&n_slots, __ATOMIC_ACQUIRE);
  for (int64_t i = 0; i < n; i++)
    if (slots[i].len == key->len && memcmp(slots[i].key, key->ptr, key->len) == 0)
      return __atomic_load_n(&slots[i].fn, __ATOMIC_ACQUIRE);
  return NULL;
}

static XLA_FFI_Error *fail(XLA_FFI_CallFrame *cf, const char *message) {
  XLA_FFI_Error_Create_Args args;
  memset(&args, 0, sizeof args);
  args.struct_size = XLA_FFI_Error_Create_Args_STRUCT_SIZE;
  args.message = message;
  args.errc = XLA_FFI_Error_Code_INTERNAL;
  return cf->api->XLA_FFI_Error_Create(&args);
}

/* 1: answered (the metadata query, or a stage other than execute); 0: execute the call */
static int answered(XLA_FFI_CallFrame *cf) {
  /* XLA_FFI_Extension_Base in jaxlib 0.10, XLA_FFI_InternalExtension in 0.11: same fields */
  __typeof__(cf->extension_start) ext = cf->extension_start;
  if (ext && ext->type == XLA_FFI_Extension_Metadata) {
    XLA_FFI_Metadata *m = ((XLA_FFI_Metadata_Extension *)ext)->metadata;
    m->api_version.struct_size = XLA_FFI_Api_Version_STRUCT_SIZE;
    m->api_version.extension_start = NULL;
    m->api_version.major_version = XLA_FFI_API_MAJOR;
    m->api_version.minor_version = XLA_FFI_API_MINOR;
    m->traits = 0;
    return 1;
  }
  return cf->stage != XLA_FFI_ExecutionStage_EXECUTE;
}

static void *attr(XLA_FFI_CallFrame *cf, const char *name, XLA_FFI_AttrType type) {
  size_t len = strlen(name);
  for (int64_t i = 0; i < cf->attrs.size; i++)
    if (cf->attrs.types[i] == type && cf->attrs.names[i]->len == len
        && memcmp(cf->attrs.names[i]->ptr, name, len) == 0)
      return cf->attrs.attrs[i];
  return NULL;
}

static int64_t elements(const XLA_FFI_Buffer *b) {
  int64_t n = 1;
  for (int64_t i = 0; i < b->rank; i++) n *= b->dims[i];
  return n;
}

static void *target(XLA_FFI_CallFrame *cf, int64_t n_args, int64_t n_rets) {
  if (cf->args.size != n_args || cf->rets.size != n_rets) return NULL;
  XLA_FFI_ByteSpan *key = attr(cf, "key", XLA_FFI_AttrType_STRING);
  return key ? lookup(key) : NULL;
}

typedef void (*rollout_fn)(int64_t, const void *, void *, int);
typedef int (*flag_fn)(void);
typedef void (*report_fn)(int64_t, double);

XLA_FFI_Error *alssa_bridge_rollout(XLA_FFI_CallFrame *cf) {
  if (answered(cf)) return NULL;
  rollout_fn fn = (rollout_fn)target(cf, 1, 1);
  XLA_FFI_Scalar *threads = attr(cf, "threads", XLA_FFI_AttrType_SCALAR);
  if (!fn || !threads || threads->dtype != XLA_FFI_DataType_S64)
    return fail(cf, "alssa_jax: no C rollout registered under this key in this process");
  XLA_FFI_Buffer *in = cf->args.args[0], *out = cf->rets.rets[0];
  if (in->rank < 1 || out->rank != in->rank || in->dtype != out->dtype)
    return fail(cf, "alssa_jax: the C rollout takes (..., n_in) rows and returns (..., n_out)");
  int64_t n_in = in->dims[in->rank - 1];
  int64_t rows = n_in ? elements(in) / n_in : 0;          /* every leading axis: rows (vmap) */
  if (rows) fn(rows, in->data, out->data, (int)*(int64_t *)threads->value);
  return NULL;
}

XLA_FFI_Error *alssa_bridge_flag(XLA_FFI_CallFrame *cf) {
  if (answered(cf)) return NULL;
  flag_fn fn = (flag_fn)target(cf, 1, 1);
  if (!fn) return fail(cf, "alssa_jax: no flag registered under this key in this process");
  XLA_FFI_Buffer *out = cf->rets.rets[0];
  uint8_t value = fn() ? 1 : 0;
  memset(out->data, value, (size_t)elements(out));       /* PRED: one byte an element */
  return NULL;
}

/* the report's callback and its (t, value) buffers, checked: NULL, else the call's error */
static XLA_FFI_Error *report_args(XLA_FFI_CallFrame *cf, report_fn *fn, XLA_FFI_Buffer **t,
                                  XLA_FFI_Buffer **v) {
  *fn = (report_fn)target(cf, 2, 0);
  if (!*fn) return fail(cf, "alssa_jax: no report registered under this key in this process");
  *t = cf->args.args[0];
  *v = cf->args.args[1];
  if ((*t)->dtype != XLA_FFI_DataType_S32 || elements(*t) != elements(*v)
      || ((*v)->dtype != XLA_FFI_DataType_F32 && (*v)->dtype != XLA_FFI_DataType_F64))
    return fail(cf, "alssa_jax: report takes int32 iterations and float values of one shape");
  return NULL;
}

static void report_each(report_fn fn, const int32_t *ts, const void *vs, int64_t n, int f64) {
  for (int64_t i = 0; i < n; i++)
    fn(ts[i], f64 ? ((const double *)vs)[i] : ((const float *)vs)[i]);
}

XLA_FFI_Error *alssa_bridge_report(XLA_FFI_CallFrame *cf) {
  if (answered(cf)) return NULL;
  report_fn fn;
  XLA_FFI_Buffer *t, *v;
  XLA_FFI_Error *error = report_args(cf, &fn, &t, &v);
  if (!error)
    report_each(fn, t->data, v->data, elements(v), v->dtype == XLA_FFI_DataType_F64);
  return error;
}

/* The same two calls in CUDA programs: the buffers are device memory, copied on XLA's stream
   (XLA_FFI_Stream_Get) through CUDA driver functions that Python registered in the table under
   "cuda:<name>" (from libcuda.so.1; no CUDA header or library is needed to build this). */
typedef int cu_result;
typedef cu_result (*cu_get_ctx_t)(void *stream, void **ctx);                /* cuStreamGetCtx */
typedef cu_result (*cu_push_t)(void *ctx);                                  /* cuCtxPushCurrent_v2 */
typedef cu_result (*cu_pop_t)(void **ctx);                                  /* cuCtxPopCurrent_v2 */
typedef cu_result (*cu_sync_t)(void *stream);                               /* cuStreamSynchronize */
typedef cu_result (*cu_dtoh_t)(void *dst, uint64_t src, size_t n, void *stream);
typedef cu_result (*cu_htod_t)(uint64_t dst, const void *src, size_t n, void *stream);

typedef struct {
  void *stream, *ctx;
  cu_pop_t pop; cu_sync_t sync; cu_dtoh_t dtoh; cu_htod_t htod;
} cuda_call_t;

static void *named(const char *key) {
  XLA_FFI_ByteSpan span = {key, strlen(key)};
  return lookup(&span);
}

/* NULL: the call's stream and context are set up (end with cuda_end); else why not */
static const char *cuda_begin(XLA_FFI_CallFrame *cf, cuda_call_t *c) {
  cu_get_ctx_t get_ctx = (cu_get_ctx_t)named("cuda:cuStreamGetCtx");
  cu_push_t push = (cu_push_t)named("cuda:cuCtxPushCurrent_v2");
  c->pop = (cu_pop_t)named("cuda:cuCtxPopCurrent_v2");
  c->sync = (cu_sync_t)named("cuda:cuStreamSynchronize");
  c->dtoh = (cu_dtoh_t)named("cuda:cuMemcpyDtoHAsync_v2");
  c->htod = (cu_htod_t)named("cuda:cuMemcpyHtoDAsync_v2");
  if (!get_ctx || !push || !c->pop || !c->sync || !c->dtoh || !c->htod)
    return "alssa_jax: the CUDA driver functions are not registered in this process";
  XLA_FFI_Stream_Get_Args args;
  memset(&args, 0, sizeof args);
  args.struct_size = XLA_FFI_Stream_Get_Args_STRUCT_SIZE;
  args.ctx = cf->ctx;
  XLA_FFI_Error *error = cf->api->XLA_FFI_Stream_Get(&args);
  if (error) {
    XLA_FFI_Error_Destroy_Args destroy;
    memset(&destroy, 0, sizeof destroy);
    destroy.struct_size = XLA_FFI_Error_Destroy_Args_STRUCT_SIZE;
    destroy.error = error;
    cf->api->XLA_FFI_Error_Destroy(&destroy);
    return "alssa_jax: XLA gave this call no CUDA stream";
  }
  c->stream = args.stream;
  if (get_ctx(c->stream, &c->ctx) != 0 || push(c->ctx) != 0)
    return "alssa_jax: no CUDA context for this call's stream";
  return NULL;
}

static void cuda_end(cuda_call_t *c) {
  void *previous;
  c->pop(&previous);
}

XLA_FFI_Error *alssa_bridge_flag_cuda(XLA_FFI_CallFrame *cf) {
  if (answered(cf)) return NULL;
  flag_fn fn = (flag_fn)target(cf, 1, 1);
  if (!fn) return fail(cf, "alssa_jax: no flag registered under this key in this process");
  XLA_FFI_Buffer *out = cf->rets.rets[0];
  size_t n = (size_t)elements(out);
  uint8_t small[64];
  uint8_t *host = n <= sizeof small ? small : malloc(n);
  if (!host) return fail(cf, "alssa_jax: out of host memory");
  memset(host, fn() ? 1 : 0, n);                            /* PRED: one byte an element */
  cuda_call_t c;
  const char *why = cuda_begin(cf, &c);
  if (!why) {
    if (n && (c.htod((uint64_t)(uintptr_t)out->data, host, n, c.stream) != 0
              || c.sync(c.stream) != 0))
      why = "alssa_jax: copying the flag to the GPU failed";
    cuda_end(&c);
  }
  if (host != small) free(host);
  return why ? fail(cf, why) : NULL;
}

XLA_FFI_Error *alssa_bridge_report_cuda(XLA_FFI_CallFrame *cf) {
  if (answered(cf)) return NULL;
  report_fn fn;
  XLA_FFI_Buffer *t, *v;
  XLA_FFI_Error *error = report_args(cf, &fn, &t, &v);
  int64_t n = elements(v);
  if (error || n == 0) return error;
  size_t width = v->dtype == XLA_FFI_DataType_F64 ? 8 : 4;
  int32_t *ts = malloc((size_t)n * 4);
  char *vs = malloc((size_t)n * width);
  cuda_call_t c;
  const char *why = ts && vs ? cuda_begin(cf, &c) : "alssa_jax: out of host memory";
  if (!why) {
    if (c.dtoh(ts, (uint64_t)(uintptr_t)t->data, (size_t)n * 4, c.stream) != 0
        || c.dtoh(vs, (uint64_t)(uintptr_t)v->data, (size_t)n * width, c.stream) != 0
        || c.sync(c.stream) != 0)
      why = "alssa_jax: copying the report from the GPU failed";
    cuda_end(&c);
  }
  if (!why) report_each(fn, ts, vs, n, width == 8);
  free(ts);
  free(vs);
  return why ? fail(cf, why) : NULL;
}
"""

_FLAG_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int)
_REPORT_CALLBACK = ctypes.CFUNCTYPE(None, ctypes.c_int64, ctypes.c_double)
# what the CUDA handlers call, looked up in libcuda.so.1 (the driver: on every CUDA host)
CUDA_FUNCTIONS = ("cuStreamGetCtx", "cuCtxPushCurrent_v2", "cuCtxPopCurrent_v2",
                  "cuStreamSynchronize", "cuMemcpyDtoHAsync_v2", "cuMemcpyHtoDAsync_v2")

_LOCK = threading.Lock()
_BRIDGE: ctypes.CDLL | None = None
_FAILED: str | None = None                 # why the bridge cannot be had here (once per process)
_CUDA_LOCK = threading.Lock()
_CUDA_OK: bool | None = None               # the CUDA handlers passed their check (once a process)
_CUDA_FAILED: str | None = None            # why not
_KEEP: dict[str, object] = {}              # what a registered pointer points into, kept alive
_RELAY_IDS = itertools.count()


def _build() -> ctypes.CDLL:
    include = jax.ffi.include_dir()
    header = Path(include, "xla", "ffi", "api", "c_api.h").read_bytes()
    # the header's hash in the source: compile_c's cache key is the toolchain and the source
    source = f"/* c_api.h sha256 {hashlib.sha256(header).hexdigest()} */\n" + C_SOURCE
    path, _ = compile_c(source, include_dirs=(include,), name="ffi-bridge")
    lib = ctypes.CDLL(str(path))
    lib.alssa_bridge_register.argtypes = [ctypes.c_char_p, ctypes.c_void_p]
    lib.alssa_bridge_register.restype = ctypes.c_int
    for name, symbol in ((ROLLOUT_TARGET, lib.alssa_bridge_rollout),
                         (FLAG_TARGET, lib.alssa_bridge_flag),
                         (REPORT_TARGET, lib.alssa_bridge_report)):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(symbol), platform="cpu")
    return lib


def _bridge() -> ctypes.CDLL | None:
    global _BRIDGE, _FAILED
    with _LOCK:
        if _BRIDGE is None and _FAILED is None:
            if os.environ.get("ALSSA_JAX_NO_FFI"):
                _FAILED = "ALSSA_JAX_NO_FFI is set"
            else:
                try:
                    _BRIDGE = _build()
                except Exception as exc:               # no header, no compiler, a failed build
                    _FAILED = f"{type(exc).__name__}: {exc}"
        return _BRIDGE


def _set_slot(key: str, pointer: int, keep: object) -> bool:
    """Point `key` at address `pointer` in the bridge's table (`keep`, what owns it, stays
    alive); False if the table is full."""
    with _LOCK:
        if _BRIDGE.alssa_bridge_register(key.encode(), ctypes.c_void_p(pointer)) != 0:
            return False
        _KEEP[key] = keep
    return True


def _check_cuda() -> None:
    """Run the flag and the report through the CUDA handlers once, on the first GPU, and compare
    with what they must give: a stop flag set at the second read, two values an iteration.
    Raises if anything differs or fails (the caller then keeps the Python callbacks)."""
    reads = itertools.count(1)
    seen: list[tuple[int, float]] = []
    flag = _register_callback("check-flag", _FLAG_CALLBACK, lambda: next(reads) >= 2)
    report = _register_callback("check-report", _REPORT_CALLBACK,
                                lambda t, v: seen.append((int(t), float(v))))
    if flag is None or report is None:
        raise RuntimeError("the bridge's table is full")

    def program(x):
        def body(carry):
            t, _, acc = carry
            acc = acc + x
            _report_call(report)(t, acc)
            return t + 1, _flag_call(flag)(t), acc

        return jax.lax.while_loop(lambda c: (c[0] < 5) & ~c[1], body,
                                  (jnp.int32(0), jnp.asarray(False), x))

    with jax.ensure_compile_time_eval():          # called while a search is traced: run it now
        x = jax.device_put(np.asarray([1.5, 2.5], np.float32), jax.devices("gpu")[0])
        t, stopped, acc = jax.block_until_ready(jax.jit(program)(x))
    got = (int(t), bool(stopped), np.asarray(acc).tolist(), seen)
    want = (2, True, [4.5, 7.5], [(0, 3.0), (0, 5.0), (1, 4.5), (1, 7.5)])
    if got != want:
        raise RuntimeError(f"the CUDA flag and report gave {got}, not {want}")


def _register_cuda_targets() -> None:
    """The flag and report targets for CUDA programs: the bridge's CUDA handlers."""
    for name, symbol in ((FLAG_TARGET, _BRIDGE.alssa_bridge_flag_cuda),
                         (REPORT_TARGET, _BRIDGE.alssa_bridge_report_cuda)):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(symbol), platform="CUDA")


def assume_cuda_for_compile_only() -> bool:
    """For compile-only GPU builds on a host without a GPU (benchmarks/gpu_compile_only.py),
    where nothing runs: GPU programs traced from now on get the FFI flag and report, their CUDA
    targets registered without the check (which needs a GPU). False if the bridge cannot be built."""
    global _CUDA_OK, _CUDA_FAILED
    with _CUDA_LOCK:
        if _bridge() is None:
            return False
        _register_cuda_targets()
        _CUDA_OK, _CUDA_FAILED = True, None
        return True


def _cuda() -> bool:
    """Whether GPU programs traced now can call the host through the bridge: the CUDA handlers
    registered and checked once a process on this host's first GPU (a small program's compile
    and run; its time on a GPU is not measured yet)."""
    global _CUDA_OK, _CUDA_FAILED
    with _CUDA_LOCK:
        if _CUDA_OK is None:
            try:
                if _bridge() is None:
                    raise RuntimeError(f"no bridge ({_FAILED})")
                driver = ctypes.CDLL("libcuda.so.1")
                for name in CUDA_FUNCTIONS:
                    address = ctypes.cast(getattr(driver, name), ctypes.c_void_p).value
                    if not _set_slot(f"cuda:{name}", address, driver):
                        raise RuntimeError("the bridge's table is full")
                _register_cuda_targets()
                _check_cuda()
                _CUDA_OK = True
            except Exception as exc:              # no driver, no GPU, ROCm, a failed check
                _CUDA_OK, _CUDA_FAILED = False, f"{type(exc).__name__}: {exc}"
        return _CUDA_OK


def available() -> bool:
    """Whether programs traced now can call the host through the bridge: one device, and either
    a CPU program (the bridge built and loaded) or a GPU program on a CUDA host whose handlers
    passed their check; else the callers use Python callbacks. ALSSA_JAX_NO_FFI=1 turns it off.
    (The C rollout is for CPU programs only: see rollout_fn.)"""
    from ._platform import trace_platform
    from .sharding import current_mesh

    # one device: a side-effecting custom call in a partitioned program needs a sharding
    # (XLA's SPMD partitioner refuses it without), which the Python callbacks carry
    mesh = current_mesh()
    if mesh is not None and mesh.size != 1:
        return False
    platform = trace_platform()
    if platform == "cpu":
        return _bridge() is not None
    return platform == "gpu" and _cuda()


def unavailable_reason() -> str | None:
    """Why the bridge could not be had in this process (None if it could, or was not asked
    for); for GPU programs, why its CUDA handlers could not."""
    from ._platform import trace_platform

    if _FAILED is None and trace_platform() == "gpu":
        return _CUDA_FAILED
    return _FAILED


def summary() -> dict:
    """How this process's compiled programs call the host, for a record: per platform asked for,
    "ffi" or "callbacks (<why>)" (a platform never asked for is left out)."""
    out = {}
    if _BRIDGE is not None or _FAILED is not None:
        out["cpu"] = "ffi" if _BRIDGE is not None else f"callbacks ({_FAILED})"
    if _CUDA_OK is not None:
        out["gpu"] = "ffi" if _CUDA_OK else f"callbacks ({_CUDA_FAILED})"
    return out


def _register(key: str, pointer: int, keep: object) -> bool:
    """Point `key` at the C function at address `pointer` (`keep`, what owns it, stays alive);
    False if the bridge is unavailable or its table is full (the caller then uses a callback)."""
    return available() and _set_slot(key, pointer, keep)


def _relay_key(kind: str) -> str:
    """A new key for a host object of this process: the n-th one made here has the same key in
    every process that makes them in the same order, so their programs are cached alike."""
    return f"{kind}-{next(_RELAY_IDS)}"


def _register_callback(key: str, ctype, fn) -> str | None:
    """fn wrapped as a ctypes callback of type `ctype` and registered under `key` (returned);
    None where the table is full."""
    callback = ctype(fn)
    if not _set_slot(key, ctypes.cast(callback, ctypes.c_void_p).value, callback):
        return None
    return key


def rollout_fn(key: str, pointer: int, keep: object, *, threads: int, n_out: int):
    """packed (..., n_in) -> (..., n_out) in packed's dtype (every leading axis a row, as under
    vmap), through the C function at `pointer` (``alssa_rollout``'s signature) registered under
    `key`, a name that is the same in every process for the same C; None where the bridge cannot
    be used (then use a callback) or the program is not for the CPU."""
    from ._platform import trace_platform

    if trace_platform() != "cpu" or not _register(key, pointer, keep):
        return None

    def call(packed):
        out = jax.ShapeDtypeStruct((*packed.shape[:-1], n_out), packed.dtype)
        return jax.ffi.ffi_call(ROLLOUT_TARGET, out, vmap_method="broadcast_all")(
            packed, key=key, threads=np.int64(threads))

    return call


def _flag_call(key: str):
    """t -> the flag registered under key, as an unbatched bool scalar (a side effect)."""
    def call(t):
        out = jax.ShapeDtypeStruct((), jnp.bool_)
        read_flag = jax.ffi.ffi_call(FLAG_TARGET, out, has_side_effect=True,
                                     vmap_method="broadcast_all")
        return read_flag(jnp.asarray(t, jnp.int32), key=key)

    return call


def _report_call(key: str):
    """(t, value) -> None: the report registered under key, for each element of value."""
    def call(t, value) -> None:
        value = jnp.asarray(value)
        t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), value.shape)
        jax.ffi.ffi_call(REPORT_TARGET, (), has_side_effect=True, vmap_method="broadcast_all")(
            t, value, key=key)

    return call


def flag_fn(is_set):
    """t -> bool(is_set()) as an unbatched bool scalar, read when t is computed (a side effect:
    never removed or moved out of its loop; an exception reads as False); None where the bridge
    cannot be used."""
    def read() -> int:
        try:
            return 1 if is_set() else 0
        except Exception:
            return 0

    if not available():
        return None
    key = _register_callback(_relay_key("flag"), _FLAG_CALLBACK, read)
    return None if key is None else _flag_call(key)


def report_fn(fn):
    """(t, value) -> None calling fn(int(t), float(v)) for each element v of value, in order (a
    side effect; exceptions are dropped: a progress line must not end a search); None where the
    bridge cannot be used."""
    def report(t, value) -> None:
        try:
            fn(int(t), float(value))
        except Exception:
            pass

    if not available():
        return None
    key = _register_callback(_relay_key("report"), _REPORT_CALLBACK, report)
    return None if key is None else _report_call(key)


__all__ = ["available", "unavailable_reason", "summary", "rollout_fn", "flag_fn", "report_fn", "C_SOURCE",
           "ROLLOUT_TARGET", "FLAG_TARGET", "REPORT_TARGET", "CUDA_FUNCTIONS"]
