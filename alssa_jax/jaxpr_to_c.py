"""A jaxpr -> C emitter for small, statically shaped, loop-carrying JAX functions.

The C is a compiled artefact of the traced JAX function, not a second copy of its maths: every
array is expanded into one C value per element at emit time (shapes are static and small), so
reshapes, slices, broadcasts, concatenations and constant-index updates cost no code, and each
elementwise equation becomes one C statement per element. `scan` and `while` become C loops with
the carry in mutable locals, `cond` an if-chain, `jit` / `closed_call` / `custom_jvp_call` are
inlined. Floating point follows IEEE like XLA without fast-math: NaN and Inf propagate (max/min
propagate NaN as XLA's do), so divergence detection in the traced code keeps working.

Lanes: with `lanes` = W > 0 one C function call runs W rows at once. Every value that depends on
the inputs is a GCC vector of W lanes (one row each); values that do not (constants, the loop
counter, the reference trajectory) stay C scalars and are broadcast where they meet a vector.
Transcendentals go to glibc's vector math library (libmvec, <= 4 ulp) where it has the function,
else a per-lane loop over libm. A `while` whose predicate differs between lanes runs until every
lane is done, freezing the finished ones; a `cond` on a per-lane index evaluates every branch
and selects.

Public API
----------
emit_c(closed_jaxpr, name, lanes=None)  C source of `void name(int64_t n, const T *in, T *out,
                                        int threads)`: n rows of packed inputs -> n rows of
                                        packed outputs, OpenMP over rows (groups of W rows)
default_lanes(dtype)                    W for this host's vector unit (0: none usable)
PRIMITIVES                              the primitive names with a C rule
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import gc
import math
from typing import Any, Callable

import numpy as np
from jax.extend import core as jcore

# -- C types and literals ---------------------------------------------------------------------

_CTYPES = {
    "float64": "double", "float32": "float", "bool": "int",
    "int8": "int8_t", "int16": "int16_t", "int32": "int32_t", "int64": "int64_t",
    "uint8": "uint8_t", "uint16": "uint16_t", "uint32": "uint32_t", "uint64": "uint64_t",
}
# Vector (lanes) types: one per element type that may differ between lanes; bool is a mask "vm"
# of -1 / 0 integers as wide as the program's float type.
_VTYPES = {"float64": "vd", "float32": "vf", "int32": "vi", "int64": "vl", "bool": "vm"}


def ctype(dtype) -> str:
    """The C type holding one element of `dtype` (bool as int 0/1)."""
    name = np.dtype(dtype).name
    if name not in _CTYPES:
        raise NotImplementedError(f"jaxpr_to_c: no C type for dtype {name}")
    return _CTYPES[name]


def vtype(dtype) -> str:
    """The lanes vector type of `dtype`."""
    name = np.dtype(dtype).name
    if name not in _VTYPES:
        raise NotImplementedError(f"jaxpr_to_c: no lanes vector type for dtype {name}")
    return _VTYPES[name]


def _is_float(dtype) -> bool:
    return np.issubdtype(np.dtype(dtype), np.floating)


def _is_bool(dtype) -> bool:
    return np.dtype(dtype) == np.bool_


class _Lit(str):
    """A C literal that also remembers its Python value (for static indices and folding)."""
    value: Any

    def __new__(cls, value, dtype):
        dtype = np.dtype(dtype)
        if dtype == np.bool_:
            code = "1" if bool(value) else "0"
            value = bool(value)
        elif _is_float(dtype):
            value = float(dtype.type(value))
            if math.isnan(value):
                code = "NAN"
            elif math.isinf(value):
                code = "INFINITY" if value > 0 else "(-INFINITY)"
            else:
                code = value.hex() + ("f" if dtype == np.float32 else "")
                code = f"({code})" if code.startswith("-") else code
        else:
            value = int(value)
            code = f"(({ctype(dtype)}){value})" if value >= 0 else f"(({ctype(dtype)})({value + 1}) - 1)"
        obj = super().__new__(cls, code)
        obj.value = value
        return obj


class _Vec(str):
    """A C expression of a lanes vector type (a value that differs between rows)."""
    __slots__ = ()


class _Ref(str):
    """`arr[idx]`, element idx of a C array arr (a scan's stacked outputs): outputs copy them in
    loops. arr and idx are read back from the text, so making one costs no more than a str."""
    __slots__ = ()

    @property
    def arr(self) -> str:
        return self[:self.index("[")]

    @property
    def idx(self) -> int:
        return int(self[self.index("[") + 1:-1])


class _VecRef(_Vec, _Ref):
    __slots__ = ()


def _ref(arr: str, idx, vary: bool) -> str:
    return (_VecRef if vary else _Ref)(f"{arr}[{idx}]")


def _stacked(arr: str, size: int, vary: bool) -> np.ndarray:
    """The elements arr[0] .. arr[size - 1] as a 1-D object array (a scan's stacked output)."""
    cls = _VecRef if vary else _Ref
    return _objects([cls(f"{arr}[{j}]") for j in range(size)])


def _varying(e) -> bool:
    return isinstance(e, _Vec)


class Val:
    """A JAX value in C: an object ndarray of C expressions (one per element) and its dtype."""

    def __init__(self, elems: np.ndarray, dtype):
        self.elems = elems
        self.dtype = np.dtype(dtype)

    @property
    def shape(self):
        return self.elems.shape

    def flat(self) -> list:
        return list(self.elems.reshape(-1))


def _objects(items, shape=None) -> np.ndarray:
    items = list(items)
    arr = np.empty(len(items), dtype=object)
    arr[:] = items
    return arr if shape is None else arr.reshape(shape)


def _const_val(value, dtype=None) -> Val:
    a = np.asarray(value) if dtype is None else np.asarray(value, dtype=dtype)
    return Val(_objects((_Lit(x, a.dtype) for x in a.reshape(-1)), a.shape), a.dtype)


def _static(e, what: str) -> int:
    if not isinstance(e, _Lit):
        raise NotImplementedError(f"jaxpr_to_c: {what} must be static (known when emitting)")
    return int(e.value)


# -- elementwise rules: rule(vec, dtype of the inputs, *C expressions) -> C expression -------------
# vec: the inputs are lanes vectors (of vtype(dtype)); else C scalars.

_MATH_UNARY = ("exp", "log", "sin", "cos", "tan", "tanh", "sqrt", "cbrt", "expm1", "log1p",
               "floor", "ceil", "asin", "acos", "atan", "sinh", "cosh", "asinh", "acosh",
               "atanh", "erf", "erfc")
_MATH_BINARY = ("pow", "atan2", "fmod", "nextafter")


def _fn(name):
    def rule(vec, dt, *args):
        if vec:
            return f"jx_{name}_{vtype(dt)}({', '.join(args)})"
        return f"{name}{'f' if np.dtype(dt) == np.float32 else ''}({', '.join(args)})"
    return rule


def _one(vec, dt):
    return f"jx_bc_{vtype(dt)}({_Lit(1.0, dt)})" if vec else str(_Lit(1.0, dt))


def _abs(vec, dt, a):
    if _is_float(dt):
        return f"jx_abs_{vtype(dt)}({a})" if vec else _fn("fabs")(False, dt, a)
    if vec:
        return f"jx_sel_{vtype(dt)}(__builtin_convertvector(({a}) < jx_bc_{vtype(dt)}(0), vm), -({a}), ({a}))"
    return f"(({a}) < 0 ? -({a}) : ({a}))"


def _sign(vec, dt, a):
    if _is_float(dt):
        if vec:
            return f"jx_sign_{vtype(dt)}({a})"
        one, mone = _Lit(1.0, dt), _Lit(-1.0, dt)
        return f"(({a}) > 0 ? {one} : (({a}) < 0 ? {mone} : ({a})))"
    if vec:
        v = vtype(dt)
        z = f"jx_bc_{v}(0)"
        return f"(__builtin_convertvector(({a}) < {z}, {v}) - __builtin_convertvector(({a}) > {z}, {v}))"
    return f"((({a}) > 0) - (({a}) < 0))"


def _not(vec, dt, a):
    return f"(!({a}))" if _is_bool(dt) and not vec else f"(~({a}))"


def _is_finite(vec, dt, a):
    return f"jx_isfinite_{vtype(dt)}({a})" if vec else f"(isfinite({a}) ? 1 : 0)"


_UNARY: dict[str, Callable] = {
    "neg": lambda vec, dt, a: f"(-({a}))",
    "abs": _abs,
    "sign": _sign,
    "not": _not,
    "is_finite": _is_finite,
    "square": lambda vec, dt, a: f"(({a}) * ({a}))",
    "rsqrt": lambda vec, dt, a: f"({_one(vec, dt)} / {_fn('sqrt')(vec, dt, a)})",
    "logistic": lambda vec, dt, a: (f"({_one(vec, dt)} / ({_one(vec, dt)} + "
                                    f"{_fn('exp')(vec, dt, '-(' + a + ')')}))"),
    **{p: _fn(p) for p in _MATH_UNARY},
}


def _minmax(op):
    def rule(vec, dt, a, b):
        if _is_float(dt):   # XLA semantics: a NaN in either operand gives NaN
            return f"jx_{op}_{vtype(dt) if vec else ctype(dt)}({a}, {b})"
        cmp = ">" if op == "max" else "<"
        if vec:
            return f"jx_sel_{vtype(dt)}(__builtin_convertvector(({a}) {cmp} ({b}), vm), ({a}), ({b}))"
        return f"(({a}) {cmp} ({b}) ? ({a}) : ({b}))"
    return rule


def _infix(op):
    return lambda vec, dt, a, b: f"(({a}) {op} ({b}))"


def _compare(op):
    def rule(vec, dt, a, b):
        if vec:
            return f"__builtin_convertvector(({a}) {op} ({b}), vm)"
        return f"(({a}) {op} ({b}))"
    return rule


def _rem(vec, dt, a, b):
    return _fn("fmod")(vec, dt, a, b) if _is_float(dt) else f"(({a}) % ({b}))"


_BINARY: dict[str, Callable] = {
    "add": _infix("+"), "sub": _infix("-"), "mul": _infix("*"), "div": _infix("/"),
    "rem": _rem, "pow": _fn("pow"), "atan2": _fn("atan2"), "nextafter": _fn("nextafter"),
    "max": _minmax("max"), "min": _minmax("min"),
    "and": _infix("&"), "or": _infix("|"), "xor": _infix("^"),
    "eq": _compare("=="), "ne": _compare("!="), "lt": _compare("<"), "le": _compare("<="),
    "gt": _compare(">"), "ge": _compare(">="),
}

_PRELUDE = """#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <omp.h>

static inline double jx_max_double(double a, double b) { return (a > b || a != a) ? a : b; }
static inline double jx_min_double(double a, double b) { return (a < b || a != a) ? a : b; }
static inline float jx_max_float(float a, float b) { return (a > b || a != a) ? a : b; }
static inline float jx_min_float(float a, float b) { return (a < b || a != a) ? a : b; }
"""


# -- lanes: host vector width and the vector prelude ------------------------------------------------

@functools.lru_cache(maxsize=None)
def _cpu_flags() -> frozenset:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def _vector_isa() -> tuple[int, str] | None:
    """(vector bytes, libmvec ISA letter) of this host, or None."""
    flags = _cpu_flags()
    if "avx512f" in flags:
        return 64, "e"
    if "avx2" in flags:
        return 32, "d"
    return None


def default_lanes(dtype) -> int:
    """Rows a lanes call runs at once for `dtype`: one vector register's worth (0: no SIMD)."""
    isa = _vector_isa()
    return 0 if isa is None else isa[0] // np.dtype(dtype).itemsize


@functools.lru_cache(maxsize=None)
def _libmvec():
    name = ctypes.util.find_library("mvec")
    try:
        return ctypes.CDLL(name or "libmvec.so.1")
    except OSError:
        return None


# libmvec's ISA letter by vector width in bits: SSE4 (xmm), AVX2 (ymm), AVX-512 (zmm)
MVEC_ISA_BY_BITS = {128: "b", 256: "d", 512: "e"}


def _mvec_symbol(fn: str, arity: int, lanes: int, float32: bool) -> str | None:
    """libmvec's name for `fn` on `lanes` lanes, if this host's libmvec has it: the variant of the
    vector's width (narrower than the host's register too: 4 float32 lanes on an AVX2 host call
    the SSE4 variant, whose lanes otherwise went one by one through libm)."""
    isa = _vector_isa()
    lib = _libmvec()
    bits = lanes * (32 if float32 else 64)
    if isa is None or lib is None or bits > isa[0] * 8 or bits not in MVEC_ISA_BY_BITS:
        return None
    sym = f"_ZGV{MVEC_ISA_BY_BITS[bits]}N{lanes}{'v' * arity}_{fn}{'f' if float32 else ''}"
    return sym if hasattr(lib, sym) else None


def _lanes_prelude(lanes: int, float_dtype) -> str:
    mask = "int32_t" if np.dtype(float_dtype) == np.float32 else "int64_t"
    out = [f"#define W {lanes}",
           "typedef double vd __attribute__((vector_size(8 * W)));",
           "typedef float vf __attribute__((vector_size(4 * W)));",
           "typedef int32_t vi __attribute__((vector_size(4 * W)));",
           "typedef int64_t vl __attribute__((vector_size(8 * W)));",
           f"typedef {mask} vm __attribute__((vector_size({np.dtype(float_dtype).itemsize} * W)));",
           "static inline vm jx_bc_vm(int b) { vm r; for (int l = 0; l < W; ++l) r[l] = b ? -1 : 0; return r; }",
           "static inline int jx_any(vm m) { int r = 0; for (int l = 0; l < W; ++l) r |= (m[l] != 0); return r; }",
           "static inline vm jx_sel_vm(vm m, vm a, vm b) { return (m & a) | (~m & b); }"]
    for v, c, iv in (("vd", "double", "vl"), ("vf", "float", "vi"), ("vi", "int32_t", "vi"),
                     ("vl", "int64_t", "vl")):
        out.append(f"static inline {v} jx_bc_{v}({c} s) {{ {v} r; for (int l = 0; l < W; ++l) r[l] = s; return r; }}")
        out.append(f"static inline {v} jx_sel_{v}(vm m, {v} a, {v} b) {{ {iv} k = __builtin_convertvector(m, {iv}); "
                   f"return ({v})((k & ({iv})a) | (~k & ({iv})b)); }}")
    for v, c, iv, top in (("vd", "double", "vl", "INT64_MAX"), ("vf", "float", "vi", "INT32_MAX")):
        f32 = c == "float"
        sfx = "f" if f32 else ""
        out += [
            f"static inline {v} jx_abs_{v}({v} a) {{ return ({v})(({iv})a & jx_bc_{iv}({top})); }}",
            f"static inline {v} jx_max_{v}({v} a, {v} b) {{ return jx_sel_{v}(__builtin_convertvector((a > b) | (a != a), vm), a, b); }}",
            f"static inline {v} jx_min_{v}({v} a, {v} b) {{ return jx_sel_{v}(__builtin_convertvector((a < b) | (a != a), vm), a, b); }}",
            f"static inline {v} jx_sign_{v}({v} a) {{ const {v} z = jx_bc_{v}(0); return jx_sel_{v}(__builtin_convertvector(a > z, vm), "
            f"jx_bc_{v}(1), jx_sel_{v}(__builtin_convertvector(a < z, vm), jx_bc_{v}(-1), a)); }}",
            f"static inline vm jx_isfinite_{v}({v} a) {{ return __builtin_convertvector(jx_abs_{v}(a) < jx_bc_{v}(INFINITY), vm); }}",
        ]
        for fn, arity in [(f, 1) for f in _MATH_UNARY] + [(f, 2) for f in _MATH_BINARY]:
            names = "ab"[:arity]
            params = ", ".join(f"{v} {n}" for n in names)
            sym = _mvec_symbol(fn, arity, lanes, f32)
            if sym:
                out.append(f"{v} {sym}({', '.join([v] * arity)});")
                out.append(f"static inline {v} jx_{fn}_{v}({params}) {{ return {sym}({', '.join(names)}); }}")
            else:
                lane_args = ", ".join(f"{n}[l]" for n in names)
                out.append(f"static inline {v} jx_{fn}_{v}({params}) {{ {v} r; for (int l = 0; l < W; ++l) "
                           f"r[l] = {fn}{sfx}({lane_args}); return r; }}")
    return "\n".join(out) + "\n"


# -- the emitter ----------------------------------------------------------------------------------

class _Emitter:
    def __init__(self, lanes: int = 0):
        self.lines: list[str] = []
        self.depth = 1
        self.count = 0
        self.lanes = lanes
        self.frees: dict[int, list[str]] = {}     # heap arrays to free at the end of a block
        self.stacks: dict[int, tuple] = {}        # id(elements) -> (elements, C array, varying)

    def stack(self, arr: str, size: int, vary: bool) -> np.ndarray:
        """The elements of C array arr (_stacked), remembered so that an output that is the whole
        array, in order, is copied by one loop without looking at its elements (whole_stack)."""
        elems = _stacked(arr, size, vary)
        self.stacks[id(elems)] = (elems, arr, vary)
        return elems

    def whole_stack(self, elems: np.ndarray) -> tuple[str, bool] | None:
        """(C array, varying) if elems is every element of a stack, in order; else None."""
        base = elems if elems.base is None else elems.base
        hit = self.stacks.get(id(base))
        if (hit is None or hit[0] is not base or elems.size != base.size or not elems.flags.c_contiguous
                or elems.__array_interface__["data"][0] != base.__array_interface__["data"][0]):
            return None
        return hit[1], hit[2]

    def heap_array(self, ctype_: str, name: str, size: int) -> None:
        """`ctype_ name[size]` on the heap (big stacked scan outputs would overflow a stack)."""
        self.line(f"{ctype_} *{name} = ({ctype_} *)aligned_alloc(sizeof({ctype_}), sizeof({ctype_}) * {size});")
        self.frees.setdefault(self.depth, []).append(name)

    def end_block(self) -> None:
        """Free this block's heap arrays and leave it (the caller writes the closing brace)."""
        for name in self.frees.pop(self.depth, []):
            self.line(f"free({name});")
        self.depth -= 1

    def line(self, text: str) -> None:
        self.lines.append("    " * self.depth + text)

    def fresh(self, prefix: str = "v") -> str:
        self.count += 1
        return f"{prefix}{self.count}"

    def define(self, dtype, code: str, varying: bool = False) -> str:
        name = self.fresh()
        if varying:
            self.line(f"const {vtype(dtype)} {name} = {code};")
            return _Vec(name)
        self.line(f"const {ctype(dtype)} {name} = {code};")
        return name

    def bc(self, e, dtype) -> str:
        """e as a lanes vector of vtype(dtype) (broadcast if it is a C scalar)."""
        if _varying(e):
            return e
        return f"jx_bc_{vtype(dtype)}({e})"

    def op(self, out_dtype, rule: Callable, dtypes: list, args: list) -> str:
        """One elementwise statement: rule(vec, dtypes[0], *args), as a vector if any arg varies."""
        if self.lanes and any(_varying(a) for a in args):
            return self.define(out_dtype, rule(True, dtypes[0], *(self.bc(a, d) for a, d in zip(args, dtypes))),
                               varying=True)
        return self.define(out_dtype, rule(False, dtypes[0], *args))

    def select(self, dtype, pred, cases: list, pred_is_bool: bool = True) -> str:
        """select_n on one element: cases[pred] (pred bool, or an int index)."""
        if isinstance(pred, _Lit):
            return cases[int(pred.value)]
        if self.lanes and (_varying(pred) or any(_varying(c) for c in cases)):
            vs = [self.bc(c, dtype) for c in cases]
            code = vs[-1]
            if len(cases) == 2 and pred_is_bool:
                p = pred if _varying(pred) else f"jx_bc_vm({pred})"
                return self.define(dtype, f"jx_sel_{vtype(dtype)}({p}, {vs[1]}, {vs[0]})", varying=True)
            for i in range(len(cases) - 2, -1, -1):
                m = (f"__builtin_convertvector(({pred}) == {self.bc(_Lit(i, np.int32), np.int32)}, vm)"
                     if _varying(pred) else f"jx_bc_vm(({pred}) == {i})")
                code = f"jx_sel_{vtype(dtype)}({m}, {vs[i]}, {code})"
            return self.define(dtype, code, varying=True)
        if len(cases) == 2:
            return self.define(dtype, f"(({pred}) ? ({cases[1]}) : ({cases[0]}))")
        code = cases[-1]
        for i in range(len(cases) - 2, -1, -1):
            code = f"(({pred}) == {i} ? ({cases[i]}) : ({code}))"
        return self.define(dtype, code)

    def mutable(self, val: Val, prefix: str, varying: list[bool]) -> Val:
        """Mutable locals initialised from val (a loop carry); varying[i]: element i is a vector."""
        names = []
        for e, vary in zip(val.flat(), varying):
            n = self.fresh(prefix)
            if vary:
                self.line(f"{vtype(val.dtype)} {n} = {self.bc(e, val.dtype)};")
                names.append(_Vec(n))
            else:
                self.line(f"{ctype(val.dtype)} {n} = {e};")
                names.append(n)
        return Val(_objects(names, val.shape), val.dtype)

    def assign(self, targets: list[Val], values: list[Val]) -> None:
        """targets[i] = values[i] elementwise, all read before any is written."""
        pairs = []
        for tv, vv in zip(targets, values):
            for t, v in zip(tv.flat(), vv.flat()):
                if t == v:
                    continue
                if _varying(v) and not _varying(t):
                    raise AssertionError("jaxpr_to_c: a vector assigned to a scalar")
                pairs.append((t, self.bc(v, tv.dtype) if _varying(t) else v))
        tmps = []
        for t, v in pairs:
            if isinstance(v, _Lit):
                tmps.append((t, v))
            else:
                tmp = self.fresh("t")
                self.line(f"const __typeof__({t}) {tmp} = {v};")
                tmps.append((t, tmp))
        for t, tmp in tmps:
            self.line(f"{t} = {tmp};")

    def attempt(self, emit: Callable[[list], tuple[Any, list]], flags: list):
        """Run emit(flags) -> (result, needed flags) until the vector flags of a loop settle.

        A loop carry must be a vector if its initial value or any iteration's value differs
        between lanes; emitting the body tells which, so the loop is re-emitted until stable.
        """
        mark_lines, mark_depth = len(self.lines), self.depth
        mark_frees = {d: list(v) for d, v in self.frees.items()}
        while True:
            result, needed = emit(flags)
            merged = [a or b for a, b in zip(flags, needed)]
            if merged == flags:
                return result
            del self.lines[mark_lines:]
            self.depth = mark_depth
            self.frees = {d: list(v) for d, v in mark_frees.items()}
            flags = merged

    # -- jaxprs ---------------------------------------------------------------------------------

    def closed(self, cj, args: list[Val]) -> list[Val]:
        return self.jaxpr(cj.jaxpr, [_const_val(np.asarray(c)) for c in cj.consts], args)

    def jaxpr(self, jaxpr, consts: list[Val], args: list[Val]) -> list[Val]:
        env: dict[Any, Val] = {}

        def read(atom) -> Val:
            if isinstance(atom, jcore.Literal):
                return _const_val(np.asarray(atom.val, dtype=atom.aval.dtype))
            return env[atom]

        for v, x in zip(jaxpr.constvars, consts):
            env[v] = x
        if len(args) != len(jaxpr.invars):
            raise ValueError(f"jaxpr_to_c: {len(args)} arguments for {len(jaxpr.invars)} inputs")
        for v, x in zip(jaxpr.invars, args):
            env[v] = x
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            rule = _RULES.get(name)
            if rule is None:
                if name in _UNARY or name in _BINARY:
                    rule = _elementwise
                else:
                    raise NotImplementedError(f"jaxpr_to_c: no C rule for primitive {name!r}")
            outs = rule(self, eqn, [read(a) for a in eqn.invars])
            for v, o in zip(eqn.outvars, outs):
                if not isinstance(v, jcore.DropVar):
                    env[v] = o
        return [read(a) for a in jaxpr.outvars]


def _out_aval(eqn, i=0):
    return eqn.outvars[i].aval


def _elementwise(em: _Emitter, eqn, ins: list[Val]) -> list[Val]:
    name, aval = eqn.primitive.name, _out_aval(eqn)
    arrays = np.broadcast_arrays(*[x.elems for x in ins])
    dtypes = [x.dtype for x in ins]
    rule = _UNARY.get(name) or _BINARY[name]
    out = [em.op(aval.dtype, rule, dtypes, list(items)) for items in zip(*(a.reshape(-1) for a in arrays))]
    return [Val(_objects(out, aval.shape), aval.dtype)]


def _select_n(em, eqn, ins):
    aval = _out_aval(eqn)
    arrays = np.broadcast_arrays(*[x.elems for x in ins])
    pred_is_bool = _is_bool(ins[0].dtype)
    out = [em.select(aval.dtype, items[0], list(items[1:]), pred_is_bool)
           for items in zip(*(a.reshape(-1) for a in arrays))]
    return [Val(_objects(out, aval.shape), aval.dtype)]


def _clamp(em, eqn, ins):
    lo, x, hi = np.broadcast_arrays(*[v.elems for v in ins])
    dt, aval = ins[1].dtype, _out_aval(eqn)
    mx, mn = _minmax("max"), _minmax("min")
    out = [em.op(dt, mn, [dt, dt], [em.op(dt, mx, [dt, dt], [b, a]), c])
           for a, b, c in zip(lo.reshape(-1), x.reshape(-1), hi.reshape(-1))]
    return [Val(_objects(out, aval.shape), aval.dtype)]


def _integer_pow(em, eqn, ins):
    """x ** y by repeated squaring, in the order JAX's own lowering multiplies."""
    (x,), y, aval = ins, eqn.params["y"], _out_aval(eqn)
    dt = aval.dtype
    mul, div = _BINARY["mul"], _BINARY["div"]
    out = []
    for e in x.flat():
        acc, base, n = None, e, abs(y)
        while n > 0:
            if n & 1:
                acc = base if acc is None else em.op(dt, mul, [dt, dt], [acc, base])
            n >>= 1
            if n > 0:
                base = em.op(dt, mul, [dt, dt], [base, base])
        if acc is None:
            acc = _Lit(1, dt)
        if y < 0:
            acc = em.op(dt, div, [dt, dt], [_Lit(1, dt), acc])
        out.append(acc)
    return [Val(_objects(out, aval.shape), dt)]


def _convert_rule(new):
    def rule(vec, dt, a):
        if vec:
            if _is_bool(new):
                return f"__builtin_convertvector(({a}) != jx_bc_{vtype(dt)}(0), vm)"
            if _is_bool(dt):
                return f"__builtin_convertvector(-({a}), {vtype(new)})"
            return f"__builtin_convertvector({a}, {vtype(new)})"
        if _is_bool(new):
            return f"(({a}) != 0)"
        return f"({ctype(new)})({a})"
    return rule


def _convert(em, eqn, ins):
    (x,), aval = ins, _out_aval(eqn)
    new = np.dtype(eqn.params["new_dtype"])
    if new == x.dtype:
        return [Val(x.elems, new)]
    out = []
    for e in x.flat():
        if isinstance(e, _Lit):
            v = e.value
            out.append(_Lit(v if _is_float(new) or _is_bool(new) else math.trunc(v), new))
        else:
            out.append(em.op(new, _convert_rule(new), [x.dtype], [e]))
    return [Val(_objects(out, aval.shape), new)]


def _identity(em, eqn, ins):
    return [Val(x.elems, x.dtype) for x in ins]


def _broadcast_in_dim(em, eqn, ins):
    x, shape, dims = ins[0], tuple(eqn.params["shape"]), eqn.params["broadcast_dimensions"]
    expanded = x.elems.reshape([x.shape[dims.index(i)] if i in dims else 1 for i in range(len(shape))])
    return [Val(np.broadcast_to(expanded, shape), x.dtype)]


def _reshape(em, eqn, ins):
    aval = _out_aval(eqn)
    if eqn.params.get("dimensions") not in (None, ()):
        raise NotImplementedError("jaxpr_to_c: reshape with dimensions")
    return [Val(ins[0].elems.reshape(aval.shape), ins[0].dtype)]


def _squeeze(em, eqn, ins):
    return [Val(ins[0].elems.reshape(_out_aval(eqn).shape), ins[0].dtype)]


def _transpose(em, eqn, ins):
    return [Val(ins[0].elems.transpose(eqn.params["permutation"]), ins[0].dtype)]


def _rev(em, eqn, ins):
    return [Val(np.flip(ins[0].elems, tuple(eqn.params["dimensions"])), ins[0].dtype)]


def _slice(em, eqn, ins):
    p = eqn.params
    strides = p["strides"] or (1,) * len(p["start_indices"])
    index = tuple(slice(a, b, s) for a, b, s in zip(p["start_indices"], p["limit_indices"], strides))
    return [Val(ins[0].elems[index], ins[0].dtype)]


def _concatenate(em, eqn, ins):
    return [Val(np.concatenate([x.elems for x in ins], axis=eqn.params["dimension"]), ins[0].dtype)]


def _stack(em, eqn, ins):
    return [Val(np.stack([x.elems for x in ins], axis=eqn.params["axis"]), ins[0].dtype)]


def _split(em, eqn, ins):
    x, axis = ins[0], eqn.params["axis"]
    cuts = np.cumsum(eqn.params["sizes"])[:-1]
    return [Val(part, x.dtype) for part in np.split(x.elems, cuts, axis=axis)]


def _clamped_starts(shape, sizes, starts):
    return tuple(min(max(s, 0), n - k) for s, n, k in zip(starts, shape, sizes))


def _dynamic_slice(em, eqn, ins):
    x, sizes = ins[0], eqn.params["slice_sizes"]
    starts = _clamped_starts(x.shape, sizes, [_static(i.elems.item(), "dynamic_slice index")
                                              for i in ins[1:]])
    return [Val(x.elems[tuple(slice(s, s + k) for s, k in zip(starts, sizes))], x.dtype)]


def _dynamic_update_slice(em, eqn, ins):
    x, upd = ins[0], ins[1]
    starts = _clamped_starts(x.shape, upd.shape, [_static(i.elems.item(), "dynamic_update_slice index")
                                                  for i in ins[2:]])
    out = x.elems.copy()
    out[tuple(slice(s, s + k) for s, k in zip(starts, upd.shape))] = upd.elems
    return [Val(out, x.dtype)]


def _iota(em, eqn, ins):
    p = eqn.params
    shape, dim = tuple(p["shape"]), p["dimension"]
    values = np.broadcast_to(np.arange(shape[dim]).reshape([-1 if i == dim else 1
                                                            for i in range(len(shape))]), shape)
    return [_const_val(values, p["dtype"])]


def _reduce(combine: str):
    def rule(em, eqn, ins):
        x, axes, aval = ins[0], tuple(eqn.params["axes"]), _out_aval(eqn)
        keep = [i for i in range(x.elems.ndim) if i not in axes]
        moved = np.transpose(x.elems, keep + list(axes)).reshape(int(np.prod(aval.shape, dtype=int)), -1)
        dt = x.dtype
        out = []
        for row in moved:
            acc = row[0]
            for e in row[1:]:
                acc = em.op(dt, _BINARY[combine], [dt, dt], [acc, e])
            out.append(acc)
        return [Val(_objects(out, aval.shape), aval.dtype)]
    return rule


def _dot_general(em, eqn, ins):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lhs, rhs, aval = ins[0], ins[1], _out_aval(eqn)
    dt = aval.dtype
    lf = [i for i in range(lhs.elems.ndim) if i not in lc and i not in lb]
    rf = [i for i in range(rhs.elems.ndim) if i not in rc and i not in rb]
    a = np.transpose(lhs.elems, list(lb) + lf + list(lc))
    b = np.transpose(rhs.elems, list(rb) + rf + list(rc))
    nb, nl, nr = len(lb), len(lf), len(rf)
    bshape, lshape, rshape = a.shape[:nb], a.shape[nb:nb + nl], b.shape[nb:nb + nr]
    a = a.reshape(int(np.prod(bshape, dtype=int)), int(np.prod(lshape, dtype=int)), -1)
    b = b.reshape(a.shape[0], int(np.prod(rshape, dtype=int)), -1)
    mul, add = _BINARY["mul"], _BINARY["add"]
    out = []
    for bi in range(a.shape[0]):
        for i in range(a.shape[1]):
            for j in range(b.shape[1]):
                acc = _Lit(0, dt)
                for k, (x, y) in enumerate(zip(a[bi, i], b[bi, j])):
                    term = em.op(dt, mul, [dt, dt], [x, y])
                    acc = term if k == 0 else em.op(dt, add, [dt, dt], [acc, term])
                out.append(acc)
    return [Val(_objects(out, aval.shape), dt)]


def _call(em, eqn, ins):
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        sub = eqn.params.get(key)
        if sub is not None:
            break
    if isinstance(sub, jcore.ClosedJaxpr):
        return em.closed(sub, ins)
    return em.jaxpr(sub, [], ins)


def _scan_split(params):
    """(number of consts, number of carries) of a scan equation: JAX before 0.11 names them
    (``num_consts``, ``num_carry``); 0.11 holds the three groups in the ``ft_in`` flat tree."""
    if "num_consts" in params:
        return int(params["num_consts"]), int(params["num_carry"])
    consts, carry, _ = params["ft_in"].unpack()
    return len(consts), len(carry)


def _scan(em, eqn, ins):
    p = eqn.params
    body, length, reverse = p["jaxpr"], int(p["length"]), bool(p["reverse"])
    nc, nk = _scan_split(p)
    consts, init, xs = ins[:nc], ins[nc:nc + nk], ins[nc + nk:]
    y_avals = [v.aval for v in eqn.outvars[nk:]]
    sizes = [len(x.flat()) for x in init]

    def emit(flags):
        cflags, yflags = flags[:sum(sizes)], flags[sum(sizes):]
        carry, at = [], 0
        for x, n in zip(init, sizes):
            carry.append(em.mutable(x, "c", cflags[at:at + n]))
            at += n
        xs_arrays = []
        for x in xs:
            arr, inner = em.fresh("xs"), int(np.prod(x.shape[1:], dtype=int))
            elems = x.flat()
            vary = any(_varying(e) for e in elems)
            if vary:
                elems = [em.bc(e, x.dtype) for e in elems]
            qual = "static const " if all(isinstance(e, _Lit) for e in elems) else ""
            em.line(f"{qual}{vtype(x.dtype) if vary else ctype(x.dtype)} {arr}[{length * inner}] = "
                    f"{{{', '.join(elems)}}};")
            xs_arrays.append((arr, inner, x, vary))
        ys = []
        for aval, vary in zip(y_avals, yflags):
            arr, inner = em.fresh("ys"), int(np.prod(aval.shape[1:], dtype=int))
            em.heap_array(vtype(aval.dtype) if vary else ctype(aval.dtype), arr, length * inner)
            ys.append((arr, inner, aval, vary))
        it = em.fresh("it")
        em.line(f"for (int64_t {it} = 0; {it} < {length}; ++{it}) {{")
        em.depth += 1
        k = em.fresh("k")
        em.line(f"const int64_t {k} = {f'{length - 1} - {it}' if reverse else it};")
        x_slices = [Val(_objects(((_Vec if vary else str)(f"{arr}[{k} * {inner} + {j}]") for j in range(inner)),
                                 x.shape[1:]), x.dtype) for arr, inner, x, vary in xs_arrays]
        outs = em.closed(body, [*consts, *carry, *x_slices])
        for (arr, inner, aval, vary), y in zip(ys, outs[nk:]):
            for j, e in enumerate(y.flat()):
                if _varying(e) and not vary:
                    continue                                # re-emitted with a vector array
                em.line(f"{arr}[{k} * {inner} + {j}] = {em.bc(e, aval.dtype) if vary else e};")
        needed = [_varying(e) for o in outs[:nk] for e in o.flat()]
        needed += [any(_varying(e) for e in y.flat()) for y in outs[nk:]]
        if all(f or not n for f, n in zip(flags, needed)):   # else re-emitted with vectors
            em.assign(carry, outs[:nk])
        em.end_block()
        em.line("}")
        stacked = [Val(em.stack(arr, length * inner, vary).reshape(aval.shape), aval.dtype)
                   for arr, inner, aval, vary in ys]
        return [*carry, *stacked], needed

    flags = [_varying(e) for x in init for e in x.flat()] + [False] * len(y_avals)
    return em.attempt(emit, flags)


def _while(em, eqn, ins):
    p = eqn.params
    cn, bn = p["cond_nconsts"], p["body_nconsts"]
    cconsts, bconsts, init = ins[:cn], ins[cn:cn + bn], ins[cn + bn:]
    sizes = [len(x.flat()) for x in init]

    def emit(flags):
        carry, at = [], 0
        for x, n in zip(init, sizes):
            carry.append(em.mutable(x, "w", flags[at:at + n]))
            at += n
        em.line("for (;;) {")
        em.depth += 1
        (pred,) = em.closed(p["cond_jaxpr"], [*cconsts, *carry])
        pred = pred.elems.item()
        masked = _varying(pred)
        em.line(f"if (!{'jx_any' if masked else ''}({pred})) break;")
        outs = em.closed(p["body_jaxpr"], [*bconsts, *carry])
        if masked:   # lanes whose predicate is false keep their carry
            outs = [Val(_objects((em.select(o.dtype, pred, [c, e]) for c, e in zip(cv.flat(), o.flat())),
                                 o.shape), o.dtype) for cv, o in zip(carry, outs)]
        needed = [_varying(e) for o in outs for e in o.flat()]
        if all(f or not n for f, n in zip(flags, needed)):   # else re-emitted with vectors
            em.assign(carry, outs)
        em.end_block()
        em.line("}")
        return carry, needed

    return em.attempt(emit, [_varying(e) for x in init for e in x.flat()])


def _cond(em, eqn, ins):
    branches, index, ops = eqn.params["branches"], ins[0].elems.item(), ins[1:]
    if isinstance(index, _Lit):
        return em.closed(branches[min(max(int(index.value), 0), len(branches) - 1)], ops)
    if _varying(index):   # lanes take different branches: evaluate all, select per lane
        n = len(branches)
        clamped = em.op(ins[0].dtype, _minmax("min"), [ins[0].dtype] * 2,
                        [em.op(ins[0].dtype, _minmax("max"), [ins[0].dtype] * 2, [index, _Lit(0, ins[0].dtype)]),
                         _Lit(n - 1, ins[0].dtype)]) if not _is_bool(ins[0].dtype) else index
        results = [em.closed(br, ops) for br in branches]
        return [Val(_objects((em.select(r0.dtype, clamped, list(es), _is_bool(ins[0].dtype)) for es in zip(*(r[i].flat() for r in results))),
                             r0.shape), r0.dtype) for i, r0 in enumerate(results[0])]

    def emit(flags):
        results, at = [], 0
        for v in eqn.outvars:
            n = int(np.prod(v.aval.shape, dtype=int))
            names = []
            for vary in flags[at:at + n]:
                name = em.fresh("r")
                em.line(f"{vtype(v.aval.dtype) if vary else ctype(v.aval.dtype)} {name};")
                names.append(_Vec(name) if vary else name)
            results.append(Val(_objects(names, v.aval.shape), v.aval.dtype))
            at += n
        needed = [False] * len(flags)
        for i, br in enumerate(branches):
            if i == 0:
                em.line(f"if (({index}) <= 0) {{")
            elif i < len(branches) - 1:
                em.line(f"}} else if (({index}) == {i}) {{")
            else:
                em.line("} else {")
            em.depth += 1
            outs = em.closed(br, ops)
            vary = [_varying(e) for o in outs for e in o.flat()]
            needed = [a or b for a, b in zip(needed, vary)]
            if all(f or not v for v, f in zip(vary, flags)):   # else re-emitted with vectors
                em.assign(results, outs)
            em.end_block()
        em.line("}")
        return results, needed

    sizes = sum(int(np.prod(v.aval.shape, dtype=int)) for v in eqn.outvars)
    return em.attempt(emit, [False] * sizes)


_RULES: dict[str, Callable] = {
    "select_n": _select_n, "clamp": _clamp, "integer_pow": _integer_pow,
    "convert_element_type": _convert, "copy": _identity, "copy_p": _identity,
    "optimization_barrier": _identity,
    "broadcast_in_dim": _broadcast_in_dim, "reshape": _reshape, "squeeze": _squeeze,
    "expand_dims": _squeeze, "transpose": _transpose, "rev": _rev, "slice": _slice,
    "concatenate": _concatenate, "stack": _stack, "split": _split,
    "dynamic_slice": _dynamic_slice, "dynamic_update_slice": _dynamic_update_slice,
    "iota": _iota,
    "reduce_sum": _reduce("add"), "reduce_max": _reduce("max"), "reduce_min": _reduce("min"),
    "reduce_prod": _reduce("mul"), "reduce_and": _reduce("and"), "reduce_or": _reduce("or"),
    "dot_general": _dot_general,
    "jit": _call, "pjit": _call, "closed_call": _call, "core_call": _call,
    "custom_jvp_call": _call, "custom_vjp_call": _call, "custom_vjp_call_jaxpr": _call,
    "scan": _scan, "while": _while, "cond": _cond,
}

PRIMITIVES = frozenset(_RULES) | frozenset(_UNARY) | frozenset(_BINARY)


def packed_dtype(closed_jaxpr) -> np.dtype:
    """The one C element type of the packed rows: the widest float among inputs and outputs."""
    avals = [v.aval for v in closed_jaxpr.jaxpr.invars] + [v.aval for v in closed_jaxpr.jaxpr.outvars]
    floats = [np.dtype(a.dtype) for a in avals if _is_float(a.dtype)]
    return max(floats, key=lambda d: d.itemsize) if floats else np.dtype(np.float64)


def row_sizes(closed_jaxpr) -> tuple[int, int]:
    """(inputs, outputs) per packed row."""
    size = lambda vs: sum(int(np.prod(v.aval.shape, dtype=int)) for v in vs)
    return size(closed_jaxpr.jaxpr.invars), size(closed_jaxpr.jaxpr.outvars)


def _body(closed_jaxpr, t, lanes: int) -> str:
    """The statements of one row (lanes = 0) or of W = lanes rows (in/out point at row 0)."""
    tc = ctype(t)
    n_in, n_out = row_sizes(closed_jaxpr)
    em = _Emitter(lanes)
    args, offset = [], 0
    for v in closed_jaxpr.jaxpr.invars:
        dt, names = v.aval.dtype, []
        for j in range(int(np.prod(v.aval.shape, dtype=int))):
            if lanes:
                ct = ctype(dt)
                conv = (lambda x: f"-({x} != 0)") if _is_bool(dt) else (lambda x: f"({ct})({x})")
                items = ", ".join(conv(f"in[{l * n_in + offset + j}]") for l in range(lanes))
                names.append(em.define(dt, f"({vtype(dt)}){{{items}}}", varying=True))
            else:
                names.append(em.define(dt, f"({ctype(dt)})in[{offset + j}]"))
        args.append(Val(_objects(names, v.aval.shape), dt))
        offset += len(names)
    outs = em.closed(closed_jaxpr, args)
    offset = 0
    for o in outs:
        whole = em.whole_stack(o.elems)
        elems = o.flat()
        runs = [(0, len(elems), whole[0])] if whole else _runs(elems)
        for start, count, arr in runs:
            if arr is None:
                es, at = [elems[start]], f"{offset}"
            else:                     # a contiguous run of a stacked scan output: one loop
                em.line(f"for (int64_t j = 0; j < {count}; ++j) {{")
                em.depth += 1
                es, at = [_ref(arr, f"{elems[start].idx} + j", _varying(elems[start]))], f"{offset} + j"
            for e in es:
                if not lanes:
                    em.line(f"out[{at}] = ({tc})({e});")
                    continue
                for l in range(lanes):
                    value = f"({e})[{l}]" if _varying(e) else f"({e})"
                    if _is_bool(o.dtype) and _varying(e):
                        value = f"({value} != 0)"
                    em.line(f"out[{l * n_out} + {at}] = ({tc}){value};")
            if arr is not None:
                em.depth -= 1
                em.line("}")
            offset += count
    for name in em.frees.pop(1, []):
        em.line(f"free({name});")
    return "\n".join(em.lines)


def _runs(elems: list):
    """(start, count, array or None): maximal runs of consecutive elements of one C array."""
    i = 0
    while i < len(elems):
        e = elems[i]
        if isinstance(e, _Ref):
            arr, idx, vary, j = e.arr, e.idx, _varying(e), i + 1
            prefix = arr + "["
            while (j < len(elems) and isinstance(elems[j], _Ref) and _varying(elems[j]) == vary
                   and elems[j] == f"{prefix}{idx + (j - i)}]"):
                j += 1
            if j - i > 1:
                yield i, j - i, arr
                i = j
                continue
        yield i, 1, None
        i += 1


@contextlib.contextmanager
def _gc_paused():
    """Python's cycle collector off for a while: emitting builds hundreds of thousands of
    short-lived strings (a trajectory's stacked outputs) that hold no cycles, and the
    collector's passes over them took half the emitting time."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def emit_c(closed_jaxpr, name: str, lanes: int | None = None) -> str:
    """C source for `void <name>(int64_t n, const T *in, T *out, int threads)`: closed_jaxpr per row.

    Row r of `in` holds every input of the jaxpr flattened and concatenated in order (row-major,
    each converted to T = packed_dtype); row r of `out` likewise the outputs. Rows run in
    parallel over `threads` OpenMP threads (<= 0: OpenMP's default, all cores). lanes: rows per
    vector call (None: default_lanes(T); 0: one row at a time, scalar C).
    """
    with _gc_paused():
        return _emit_c(closed_jaxpr, name, lanes)


def _emit_c(closed_jaxpr, name: str, lanes: int | None) -> str:
    t = packed_dtype(closed_jaxpr)
    tc = ctype(t)
    n_in, n_out = row_sizes(closed_jaxpr)
    lanes = default_lanes(t) if lanes is None else int(lanes)
    head = f"{_PRELUDE}\n/* one row: {n_in} inputs -> {n_out} outputs; {lanes or 1} row(s) a call */\n"
    if not lanes:
        return (head +
                f"static void {name}_row(const {tc} *restrict in, {tc} *restrict out) {{\n"
                f"{_body(closed_jaxpr, t, 0)}\n}}\n\n"
                f"void {name}(int64_t n, const {tc} *in, {tc} *out, int threads) {{\n"
                f"    if (threads <= 0) threads = omp_get_max_threads();\n"
                f"    #pragma omp parallel for schedule(static) num_threads(threads)\n"
                f"    for (int64_t r = 0; r < n; ++r) {name}_row(in + r * {n_in}, out + r * {n_out});\n"
                f"}}\n")
    return (head + _lanes_prelude(lanes, t) + "\n" +
            f"static void {name}_rows(const {tc} *restrict in, {tc} *restrict out) {{\n"
            f"{_body(closed_jaxpr, t, lanes)}\n}}\n\n"
            f"void {name}(int64_t n, const {tc} *in, {tc} *out, int threads) {{\n"
            f"    if (threads <= 0) threads = omp_get_max_threads();\n"
            f"    const int64_t groups = (n + W - 1) / W;\n"
            f"    #pragma omp parallel for schedule(static) num_threads(threads)\n"
            f"    for (int64_t g = 0; g < groups; ++g) {{\n"
            f"        const int64_t r0 = g * W;\n"
            f"        if (r0 + W <= n) {{ {name}_rows(in + r0 * {n_in}, out + r0 * {n_out}); continue; }}\n"
            f"        /* the last, partial group: padded with its last row */\n"
            f"        {tc} *ib = ({tc} *)malloc(sizeof({tc}) * W * {n_in}), *ob = ({tc} *)malloc(sizeof({tc}) * W * {n_out});\n"
            f"        for (int64_t l = 0; l < W; ++l) {{\n"
            f"            const int64_t r = r0 + l < n ? r0 + l : n - 1;\n"
            f"            for (int64_t j = 0; j < {n_in}; ++j) ib[l * {n_in} + j] = in[r * {n_in} + j];\n"
            f"        }}\n"
            f"        {name}_rows(ib, ob);\n"
            f"        for (int64_t l = 0; l < n - r0; ++l)\n"
            f"            for (int64_t j = 0; j < {n_out}; ++j) out[(r0 + l) * {n_out} + j] = ob[l * {n_out} + j];\n"
            f"        free(ib);\n"
            f"        free(ob);\n"
            f"    }}\n"
            f"}}\n")


__all__ = ["emit_c", "default_lanes", "packed_dtype", "row_sizes", "ctype", "vtype", "PRIMITIVES"]
