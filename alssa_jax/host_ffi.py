"""Host calls from compiled CPU programs as XLA FFI custom calls, so the program can be cached.

A search calls the host three ways from inside its compiled loop: the compiled C rollout
(`native_rollout`), the stop flag (Ctrl-C) and the progress line. Written as `jax.pure_callback`,
`io_callback` and `jax.debug.callback`, each keeps a Python object in the executable, and JAX's
persistent compilation cache refuses an executable with host callbacks: every run recompiled its
search. Here each is an XLA FFI custom call on the CPU instead, made by:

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

The three return None where the bridge cannot be used: the program is not built for the CPU
(`_platform.trace_platform()`) or is partitioned over several devices (`sharding.use_devices`),
there is no header or C compiler, the build fails, or
ALSSA_JAX_NO_FFI=1. The callers then keep the Python callbacks (a GPU program's host calls, a
host without a C compiler): the results are the same, only the program is not cached.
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
  XLA_FFI_Extension_Base *ext = cf->extension_start;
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

XLA_FFI_Error *alssa_bridge_report(XLA_FFI_CallFrame *cf) {
  if (answered(cf)) return NULL;
  report_fn fn = (report_fn)target(cf, 2, 0);
  if (!fn) return fail(cf, "alssa_jax: no report registered under this key in this process");
  XLA_FFI_Buffer *t = cf->args.args[0], *v = cf->args.args[1];
  int64_t n = elements(v);
  if (t->dtype != XLA_FFI_DataType_S32 || elements(t) != n
      || (v->dtype != XLA_FFI_DataType_F32 && v->dtype != XLA_FFI_DataType_F64))
    return fail(cf, "alssa_jax: report takes int32 iterations and float values of one shape");
  for (int64_t i = 0; i < n; i++)
    fn(((int32_t *)t->data)[i], v->dtype == XLA_FFI_DataType_F64 ? ((double *)v->data)[i]
                                                                  : ((float *)v->data)[i]);
  return NULL;
}
"""

_FLAG_CALLBACK = ctypes.CFUNCTYPE(ctypes.c_int)
_REPORT_CALLBACK = ctypes.CFUNCTYPE(None, ctypes.c_int64, ctypes.c_double)

_LOCK = threading.Lock()
_BRIDGE: ctypes.CDLL | None = None
_FAILED: str | None = None                 # why the bridge cannot be had here (once per process)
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


def available() -> bool:
    """Whether programs traced now can call the host through the bridge (a CPU program on one
    device, and the bridge built and loaded); else the callers use Python callbacks.
    ALSSA_JAX_NO_FFI=1 turns it off."""
    from ._platform import trace_platform
    from .sharding import current_mesh

    # one device: a side-effecting custom call in a partitioned program needs a sharding
    # (XLA's SPMD partitioner refuses it without), which the Python callbacks carry
    mesh = current_mesh()
    return (trace_platform() == "cpu" and (mesh is None or mesh.size == 1)
            and _bridge() is not None)


def unavailable_reason() -> str | None:
    """Why the bridge could not be had in this process (None if it could, or was not asked for)."""
    return _FAILED


def _register(key: str, pointer: int, keep: object) -> bool:
    """Point `key` at the C function at address `pointer` (`keep`, what owns it, stays alive);
    False if the bridge is unavailable or its table is full (the caller then uses a callback)."""
    if not available():
        return False
    with _LOCK:
        if _BRIDGE.alssa_bridge_register(key.encode(), ctypes.c_void_p(pointer)) != 0:
            return False
        _KEEP[key] = keep
    return True


def _relay_key(kind: str) -> str:
    """A new key for a host object of this process: the n-th one made here has the same key in
    every process that makes them in the same order, so their programs are cached alike."""
    return f"{kind}-{next(_RELAY_IDS)}"


def _register_callback(kind: str, ctype, fn) -> str | None:
    """fn wrapped as a ctypes callback of type `ctype` and registered under a new relay key
    (returned); None where the bridge cannot be used."""
    callback = ctype(fn)
    key = _relay_key(kind)
    if not _register(key, ctypes.cast(callback, ctypes.c_void_p).value, callback):
        return None
    return key


def rollout_fn(key: str, pointer: int, keep: object, *, threads: int, n_out: int):
    """packed (..., n_in) -> (..., n_out) in packed's dtype (every leading axis a row, as under
    vmap), through the C function at `pointer` (``alssa_rollout``'s signature) registered under
    `key`, a name that is the same in every process for the same C; None where the bridge cannot
    be used (then use a callback)."""
    if not _register(key, pointer, keep):
        return None

    def call(packed):
        out = jax.ShapeDtypeStruct((*packed.shape[:-1], n_out), packed.dtype)
        return jax.ffi.ffi_call(ROLLOUT_TARGET, out, vmap_method="broadcast_all")(
            packed, key=key, threads=np.int64(threads))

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

    key = _register_callback("flag", _FLAG_CALLBACK, read)
    if key is None:
        return None

    def call(t):
        out = jax.ShapeDtypeStruct((), jnp.bool_)
        read_flag = jax.ffi.ffi_call(FLAG_TARGET, out, has_side_effect=True,
                                     vmap_method="broadcast_all")
        return read_flag(jnp.asarray(t, jnp.int32), key=key)

    return call


def report_fn(fn):
    """(t, value) -> None calling fn(int(t), float(v)) for each element v of value, in order (a
    side effect; exceptions are dropped: a progress line must not end a search); None where the
    bridge cannot be used."""
    def report(t, value) -> None:
        try:
            fn(int(t), float(value))
        except Exception:
            pass

    key = _register_callback("report", _REPORT_CALLBACK, report)
    if key is None:
        return None

    def call(t, value) -> None:
        value = jnp.asarray(value)
        t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), value.shape)
        jax.ffi.ffi_call(REPORT_TARGET, (), has_side_effect=True, vmap_method="broadcast_all")(
            t, value, key=key)

    return call


__all__ = ["available", "unavailable_reason", "rollout_fn", "flag_fn", "report_fn", "C_SOURCE",
           "ROLLOUT_TARGET", "FLAG_TARGET", "REPORT_TARGET"]
