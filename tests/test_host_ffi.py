"""The XLA FFI host bridge (alssa_jax.host_ffi): the stop flag, the progress report and the C
rollout as FFI calls in CPU programs, equal to the Python callbacks they replace, and the search
executable stored by JAX's persistent cache so that a second process does not compile it. For GPU
programs, without a GPU: the CUDA check's program and expected values through the CPU handlers,
the CUDA handlers' logic in a C harness (a made-up call frame, stream and driver), their clean
errors, and the FFI calls in compile-only GPU builds."""

import json
import os
import re
import subprocess
import sys
import textwrap
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import alssa_jax
from alssa_jax import host_ffi, native_rollout, search
from alssa_jax.config import load_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = os.path.join(ROOT, "configs", "smoke.toml")
NATIVE = ["sim.backend=chain", "sim.executor=native", "sim.precision=float32"]

needs_bridge = pytest.mark.skipif(not native_rollout.toolchain_works(),
                                  reason="no C compiler that builds OpenMP here")


@pytest.fixture(autouse=True)
def _bridge_asked_afresh(monkeypatch):
    """A test before this one (same worker) may have hidden the C compiler when the bridge was
    first asked for; the process then keeps the failure. Ask again here."""
    monkeypatch.setattr(host_ffi, "_FAILED", None)
    monkeypatch.setattr(host_ffi, "_CUDA_OK", None)
    monkeypatch.setattr(host_ffi, "_CUDA_FAILED", None)


def _loop(flag, report, x, n=5):
    def body(carry):
        t, _, acc = carry
        acc = acc + x
        report(t, acc)
        return t + 1, flag(t), acc

    return jax.lax.while_loop(lambda c: (c[0] < n) & ~c[1], body, (0, False, x))


@needs_bridge
def test_flag_and_report_in_a_loop_and_under_vmap():
    assert host_ffi.available(), host_ffi.unavailable_reason()
    seen, stop = [], threading.Event()
    flag = host_ffi.flag_fn(stop.is_set)
    report = host_ffi.report_fn(lambda t, v: seen.append((t, v)))
    assert flag is not None and report is not None

    t, stopped, acc = jax.jit(lambda x: _loop(flag, report, x))(jnp.float32(1.5))
    assert (int(t), bool(stopped), float(acc)) == (5, False, 9.0)
    assert seen == [(0, 3.0), (1, 4.5), (2, 6.0), (3, 7.5), (4, 9.0)]

    seen.clear()                                  # batched values: one call per element, in order
    t, _, acc = jax.jit(jax.vmap(lambda x: _loop(flag, report, x, n=2)))(jnp.arange(3.0))
    np.testing.assert_array_equal(acc, [0.0, 3.0, 6.0])
    assert seen == [(0, 0.0), (0, 2.0), (0, 4.0), (1, 0.0), (1, 3.0), (1, 6.0)]

    seen.clear()                                  # the flag set: the loop ends after one iteration
    stop.set()
    t, stopped, _ = jax.jit(lambda x: _loop(flag, report, x))(jnp.float32(1.5))
    assert (int(t), bool(stopped), seen) == (1, True, [(0, 3.0)])


@needs_bridge
def test_a_raising_host_function_does_not_end_the_program():
    def boom(*_):
        raise RuntimeError("boom")

    flag, report = host_ffi.flag_fn(boom), host_ffi.report_fn(boom)
    t, stopped, acc = jax.jit(lambda x: _loop(flag, report, x))(jnp.float32(1.0))
    assert (int(t), bool(stopped), float(acc)) == (5, False, 6.0)   # a failing flag reads False


@needs_bridge
def test_no_program_holds_a_python_callback():
    """The search loop of a native CPU search lowers with FFI custom calls and no host callback
    (what JAX's persistent cache refuses)."""
    cfg = load_config(SMOKE, overrides=[*NATIVE, "search.iterations=2", "search.population=4", "sim.horizon=0.05"])
    engine = alssa_jax.get_engine(cfg)
    engine.activate()
    relay = search._Relay()
    run = search.make_search(engine, "alssa_rbftsm", "alssa", relay, 1, stop=relay)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(1))
    bound = jnp.zeros(6, engine.dtype)
    lowered = run.lower(keys, None, bound, bound, search.strategy_params(cfg, "alssa"))
    text = lowered.as_text()
    for target in (host_ffi.ROLLOUT_TARGET, host_ffi.FLAG_TARGET, host_ffi.REPORT_TARGET):
        assert f'"{target}"' in text or f"@{target}" in text, target
    assert "xla_python_cpu_callback" not in text and "xla_ffi_python_cpu_callback" not in text
    assert not lowered._lowering.compile_args.get("host_callbacks")


@needs_bridge
def test_results_equal_the_python_callbacks(monkeypatch):
    cfg = load_config(SMOKE, overrides=[*NATIVE, "search.iterations=4", "search.population=6", "sim.horizon=0.1"])
    with_ffi = search.run_search(alssa_jax.get_engine(cfg), quiet=True)
    monkeypatch.setattr(host_ffi, "available", lambda: False)
    with_callbacks = search.run_search(alssa_jax.get_engine(cfg), quiet=True)
    np.testing.assert_array_equal(with_ffi.best_gains, with_callbacks.best_gains)
    np.testing.assert_array_equal(with_ffi.best_objective, with_callbacks.best_objective)
    np.testing.assert_array_equal(with_ffi.history_best, with_callbacks.history_best)
    np.testing.assert_array_equal(with_ffi.history_food, with_callbacks.history_food)


@needs_bridge
def test_a_native_engine_on_a_gpu_host_runs_cpu_programs_with_ffi_calls(monkeypatch):
    """The native executor's rollouts are C on the host CPU: on a GPU host its Engine places its
    programs on the CPU device (Engine.placement), so they lower with FFI calls (which JAX's
    cache stores), not as GPU programs with Python callbacks; the same results as on a CPU host.
    ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE=1 keeps the default device (and the callbacks)."""
    from alssa_jax import _platform
    from alssa_jax.rollout import Engine
    from alssa_jax.types import broadcast_scenario

    cfg = load_config(SMOKE, overrides=[*NATIVE, "search.iterations=3", "search.population=4",
                                        "sim.horizon=0.05"])
    on_cpu_host = search.run_search(alssa_jax.get_engine(cfg), quiet=True)
    trajectory = alssa_jax.get_engine(cfg).trajectory("gftsm")

    def targets(text):            # the custom calls of a lowered (StableHLO) or compiled (HLO) text
        found = re.findall(r'custom_call @([\w.$]+)|custom_call_target="([^"]+)"', text)
        return {lowered or compiled for lowered, compiled in found}

    def lowered_metrics(engine):
        with engine.precision(), engine.placement():
            gains = engine.gains("gftsm", np.ones((3, 4)))
            return targets(engine._jit("metrics", "gftsm").lower(
                gains, broadcast_scenario(engine.scenario(), 3)).as_text())

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")   # a GPU host, as far as we ask
    monkeypatch.setattr(host_ffi.ctypes, "CDLL", _no_cuda_driver(host_ffi.ctypes.CDLL))
    traced_for = []               # the platform each C rollout call is traced for
    rollout_fn = host_ffi.rollout_fn
    monkeypatch.setattr(host_ffi, "rollout_fn", lambda *a, **k: (
        traced_for.append(_platform.trace_platform()), rollout_fn(*a, **k))[1])
    engine = Engine(cfg)                                         # traced afresh
    assert engine.device == jax.devices("cpu")[0] and engine.platform == "cpu"
    assert engine.compiler_options == native_rollout.COMPILER_OPTIONS
    with engine.placement():
        assert _platform.trace_platform() == "cpu"
    assert _platform.trace_platform() == "gpu"
    assert lowered_metrics(engine) == {host_ffi.ROLLOUT_TARGET}
    placed = search.run_search(engine, quiet=True)
    executable = search.compiled_search(engine, cfg.search.controller, cfg.search.optimizer, 1)[0]
    assert targets(executable.as_text()) == {host_ffi.ROLLOUT_TARGET, host_ffi.FLAG_TARGET,
                                             host_ffi.REPORT_TARGET}
    np.testing.assert_array_equal(placed.best_gains, on_cpu_host.best_gains)
    np.testing.assert_array_equal(placed.history_best, on_cpu_host.history_best)
    for a, b in zip(engine.trajectory("gftsm"), trajectory):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(engine.evaluate("gftsm", np.ones((2, 4))).objective,
                                  alssa_jax.get_engine(cfg).evaluate("gftsm", np.ones((2, 4))).objective)
    engine.compile_trajectory("rbf_fntsm")
    assert len(traced_for) >= 5 and set(traced_for) == {"cpu"}   # metrics x2, search, trajectory x2

    monkeypatch.setenv("ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE", "1")
    engine = Engine(cfg)
    assert engine.device is None and engine.platform == "gpu" and engine.compiler_options is None
    assert lowered_metrics(engine) == {"xla_ffi_python_cpu_callback"}


@needs_bridge
def test_an_unregistered_key_is_a_clear_error():
    def call(x):
        return jax.ffi.ffi_call(host_ffi.FLAG_TARGET, jax.ShapeDtypeStruct((), jnp.bool_),
                                has_side_effect=True)(x, key="never-registered")

    with pytest.raises(Exception, match="no flag registered under this key"):
        jax.block_until_ready(jax.jit(call)(jnp.int32(0)))


def test_a_gpu_program_without_a_cuda_gpu_keeps_the_callbacks(monkeypatch):
    from alssa_jax import _platform

    monkeypatch.setattr(host_ffi, "_CUDA_OK", None)
    monkeypatch.setattr(host_ffi.ctypes, "CDLL", _no_cuda_driver(host_ffi.ctypes.CDLL))
    with _platform.building_for("gpu"):
        assert not host_ffi.available()
        assert host_ffi.flag_fn(lambda: False) is None
        assert host_ffi.report_fn(print) is None
        assert "libcuda.so.1" in host_ffi.unavailable_reason()


def _no_cuda_driver(real_cdll):
    def cdll(name, *args, **kwargs):
        if name == "libcuda.so.1":
            raise OSError("libcuda.so.1: cannot open shared object file")
        return real_cdll(name, *args, **kwargs)

    return cdll


@needs_bridge
def test_compile_only_gpu_builds_get_the_ffi_calls():
    """benchmarks/gpu_compile_only.py: GPU programs traced after assume_cuda_for_compile_only
    hold the flag and report as FFI custom calls (no Python callback), unchecked."""
    from alssa_jax import _platform

    with _platform.building_for("gpu"):
        assert host_ffi.assume_cuda_for_compile_only()
        assert host_ffi.available() and host_ffi.summary()["gpu"] == "ffi"
        flag, report = host_ffi.flag_fn(lambda: False), host_ffi.report_fn(print)
        assert flag is not None and report is not None
        text = jax.jit(lambda x: _loop(flag, report, x)).lower(jnp.float32(1.0)).as_text()
    assert f"@{host_ffi.FLAG_TARGET}(" in text and f"@{host_ffi.REPORT_TARGET}(" in text
    assert "callback" not in text


@needs_bridge
def test_the_cuda_check_program_passes_through_the_cpu_handlers(monkeypatch):
    """_check_cuda's program and expected values, run where its FFI calls reach the CPU handlers
    (its device made the CPU): a check that a correct handler passes, and a wrong one fails."""
    real_devices = jax.devices
    monkeypatch.setattr(jax, "devices", lambda *_: real_devices("cpu"))
    assert host_ffi._bridge() is not None
    host_ffi._check_cuda()                                 # raises on any difference

    def traced(x):                         # where it runs: while a vmapped search is traced
        host_ffi._check_cuda()
        return 2 * x

    np.testing.assert_array_equal(jax.jit(jax.vmap(jax.jit(traced)))(jnp.ones(2)), [2.0, 2.0])

    class WrongReport:                                     # a report that drops the 2nd element
        def __init__(self, ctype):
            self.ctype = ctype

        def __call__(self, fn):
            return self.ctype(lambda t, v: fn(t, v) if v not in (5.0, 7.5) else None)

    monkeypatch.setattr(host_ffi, "_REPORT_CALLBACK", WrongReport(host_ffi._REPORT_CALLBACK))
    with pytest.raises(RuntimeError, match="the CUDA flag and report gave"):
        host_ffi._check_cuda()


@needs_bridge
def test_the_cuda_handlers_fail_cleanly_without_driver_or_stream():
    """The CUDA handlers registered as CPU targets: without the driver functions, then without a
    CUDA stream (a CPU call has none), each is one clear error and nothing is touched."""
    import ctypes

    lib = host_ffi._bridge()
    assert lib is not None
    for name, symbol in (("alssa_test_flag_cuda", lib.alssa_bridge_flag_cuda),
                         ("alssa_test_report_cuda", lib.alssa_bridge_report_cuda)):
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(symbol), platform="cpu")
    host_ffi._register_callback("test-flag", host_ffi._FLAG_CALLBACK, lambda: 1)
    host_ffi._register_callback("test-report", host_ffi._REPORT_CALLBACK, lambda t, v: None)

    def flag(t):
        return jax.ffi.ffi_call("alssa_test_flag_cuda", jax.ShapeDtypeStruct((), jnp.bool_),
                                has_side_effect=True)(t, key="test-flag")

    def report(t, v):
        jax.ffi.ffi_call("alssa_test_report_cuda", (), has_side_effect=True)(t, v, key="test-report")
        return v

    def set_driver(pointer, keep):
        for name in host_ffi.CUDA_FUNCTIONS:
            assert host_ffi._set_slot(f"cuda:{name}", pointer, keep)

    calls = ((flag, (jnp.int32(0),)), (report, (jnp.zeros(2, jnp.int32), jnp.ones(2))))
    succeed = ctypes.CFUNCTYPE(ctypes.c_int)(lambda: 0)     # never called: no stream comes first
    try:
        set_driver(0, None)                                 # NULL: as in a process without them
        for fn, args in calls:
            with pytest.raises(Exception, match="CUDA driver functions are not registered"):
                jax.block_until_ready(jax.jit(fn)(*args))
        set_driver(ctypes.cast(succeed, ctypes.c_void_p).value, succeed)
        for fn, args in calls:
            with pytest.raises(Exception, match="XLA gave this call no CUDA stream"):
                jax.block_until_ready(jax.jit(fn)(*args))
    finally:
        set_driver(0, None)       # the next _cuda() (asked afresh) registers the real ones again


_SECOND_PROCESS = textwrap.dedent("""
    import json, logging, sys
    import alssa_jax
    from alssa_jax import cache, search
    from alssa_jax.config import load_config
    import jax
    hits = []
    class Hits(logging.Handler):
        def emit(self, record):
            if "Persistent compilation cache hit" in record.getMessage():
                hits.append(record.args[0])
    logger = logging.getLogger("jax._src.compiler")
    logger.setLevel(logging.DEBUG)
    logger.addHandler(Hits())
    cache.enable_compilation_cache()
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    cfg = load_config(sys.argv[1], overrides=["sim.backend=chain", "sim.executor=native",
                                              "sim.precision=float32", "search.iterations=3",
                                              "search.population=4", "sim.horizon=0.05"])
    result = search.run_search(alssa_jax.get_engine(cfg), quiet=True)
    print(json.dumps({"hits": hits, "j": float(result.best_objective.min())}))
""")


@needs_bridge
def test_a_second_process_reuses_the_compiled_search(tmp_path):
    env = dict(os.environ, ALSSA_JAX_CACHE=str(tmp_path / "cache"), PYTHONPATH=ROOT)
    env.pop("ALSSA_JAX_NO_FFI", None)
    runs = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _SECOND_PROCESS, SMOKE], env=env, cwd=tmp_path,
                             capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        runs.append(json.loads(out.stdout.strip().splitlines()[-1]))
    assert "jit_run" not in runs[0]["hits"]
    assert "jit_run" in runs[1]["hits"], runs[1]
    assert runs[0]["j"] == runs[1]["j"]


# A process whose default JAX device is another than the host CPU's first (cpu:1 of two), and
# whose backend reads as a GPU: a GPU host, as far as an Engine can tell.
_AS_ON_A_GPU_HOST = textwrap.dedent("""
    import json, os, sys
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    import alssa_jax, jax
    other = jax.devices()[1]
    jax.config.update("jax_default_device", other)
    jax.default_backend = lambda: "gpu"          # Engine.device: the host CPU's device
""")

_TWO_DEVICES = _AS_ON_A_GPU_HOST + textwrap.dedent("""
    # the native engine's programs, its outputs and the search run on the host's CPU device
    # (cpu:0), and arrays a user committed to the default device (cpu:1) are moved there first
    import numpy as np
    from alssa_jax import search
    from alssa_jax.config import load_config
    from alssa_jax.rollout import Engine
    from alssa_jax.types import broadcast_scenario
    cfg = load_config(sys.argv[1], overrides=["sim.backend=chain", "sim.executor=native",
                                              "sim.precision=float64", "search.iterations=2",
                                              "search.population=4", "sim.horizon=0.05"])
    engine = Engine(cfg)
    gains = jax.device_put(np.ones((3, 4)), other)
    scen = jax.device_put(broadcast_scenario(engine.scenario(), 3), other)
    m = engine.evaluate("gftsm", gains, scen)
    tr = engine.trajectory("gftsm", jax.device_put(np.ones(4), other))
    result = search.run_search(engine, quiet=True,
                               lower=jax.device_put(np.full(6, 0.1), other), upper=np.full(6, 3.0))
    print(json.dumps({"engine": str(engine.device), "metrics": sorted(map(str, m.objective.devices())),
                      "trajectory": sorted(map(str, tr.e.devices())),
                      "j": np.asarray(m.objective).tolist(), "best": float(result.best_objective.min())}))
""")


@needs_bridge
def test_a_native_engine_runs_on_the_cpu_device_when_another_is_the_default(tmp_path):
    """Two CPU devices, the second JAX's default (as a GPU is): a native engine evaluates, records
    a trajectory and searches on the first (its `device`), inputs committed to the default device
    included; the same J as on the default device of a CPU host."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    out = subprocess.run([sys.executable, "-c", _TWO_DEVICES, SMOKE], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["engine"] == str(jax.devices("cpu")[0])
    assert got["metrics"] == got["trajectory"] == [got["engine"]]
    cfg = load_config(SMOKE, overrides=["sim.backend=chain", "sim.executor=native", "sim.precision=float64",
                                        "sim.horizon=0.05"])
    want = alssa_jax.get_engine(cfg).evaluate("gftsm", np.ones((3, 4))).objective
    np.testing.assert_array_equal(got["j"], np.asarray(want))
    assert np.isfinite(got["best"])


_GPU_HOST_CLI = _AS_ON_A_GPU_HOST + textwrap.dedent("""
    # alssa-tune with auto resolving for a 16-core GPU host: smoke's 8 rollouts fit one round of
    # native C, so the search and the evaluation run native on the host's CPU device
    from alssa_jax import auto
    auto.platform, auto.host_cores = (lambda: "gpu"), (lambda: 16)
    from alssa_jax.cli import main
    sys.exit(main(["--config", sys.argv[1], "--out", sys.argv[2], "--quiet"]))
""")


@needs_bridge
def test_alssa_tune_on_a_gpu_host_searches_a_small_batch_natively_on_the_cpu_device(tmp_path):
    """The default path on a GPU host for a search that fits one round of native C, end to end:
    the search and the float64 evaluation on the host's CPU device through FFI calls, every file
    written, and the same gains as on a CPU host."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    gpu = subprocess.run([sys.executable, "-c", _GPU_HOST_CLI, SMOKE, str(tmp_path / "gpu")], env=env,
                         cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert gpu.returncode == 0, gpu.stderr[-3000:]
    assert "GPU host, 8 rollouts an iteration fit one round" in gpu.stdout
    cpu = subprocess.run([sys.executable, "-m", "alssa_jax.cli", "--config", SMOKE, "--out",
                          str(tmp_path / "cpu"), "--quiet"], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert cpu.returncode == 0, cpu.stderr[-3000:]
    on_gpu_host, on_cpu_host = (json.loads((tmp_path / d / "result.json").read_text()) for d in ("gpu", "cpu"))
    assert on_gpu_host["resolved"]["executor"] == "native" and on_gpu_host["platform"] == "cpu"
    assert on_gpu_host["evaluation"] == {"backend": "chain", "executor": "native", "precision": "float64",
                                         "platform": "cpu"}
    assert on_gpu_host["host_calls"] == {"cpu": "ffi"}
    assert on_gpu_host["best_gains"] == on_cpu_host["best_gains"]
    assert sorted(p.name for p in (tmp_path / "gpu").iterdir()) == sorted(p.name for p in (tmp_path / "cpu").iterdir())


@needs_bridge
def test_the_c_rollout_under_vmap_equals_a_loop():
    """vmap over the native metrics function: the FFI call gets (K, B, n_in) rows and answers for
    every one of them, as a loop over K does."""
    cfg = load_config(SMOKE, overrides=[*NATIVE, "sim.horizon=0.05"])
    engine = alssa_jax.get_engine(cfg)
    with engine.precision():
        fn = engine.metrics_fn("alssa_rbftsm")
        gains = engine.gains("alssa_rbftsm", np.random.default_rng(1).uniform(0.5, 2.5, (3, 4, 6)))
        scen = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (3, 4, *np.shape(x))),
                                      engine.scenario())
        batched = jax.jit(jax.vmap(fn))(gains, scen)
        for k in range(3):
            one = jax.jit(fn)(jax.tree_util.tree_map(lambda x: x[k], gains),
                              jax.tree_util.tree_map(lambda x: x[k], scen))
            np.testing.assert_array_equal(batched.objective[k], one.objective)
    assert np.all(np.isfinite(batched.objective))


# The CUDA handlers' own logic, without a GPU: the bridge's C compiled with a harness that calls
# them with a made-up call frame, an XLA API whose stream is a made-up handle, and "driver"
# functions that copy host memory and count what they are asked (device pointers are host ones).
_CUDA_HARNESS = r"""
struct XLA_FFI_Error { char message[256]; };
static int stream_fails, ctx_fails, copy_fails, pushes, pops, syncs, destroyed, flag_value;
static void *stream_seen;
static int64_t n_logged;
static int32_t log_t[16];
static double log_v[16];
#define STREAM ((void *)0x5eed)
#define CTX ((void *)0xc0de)

static XLA_FFI_Error *error_create(XLA_FFI_Error_Create_Args *a) {
  XLA_FFI_Error *e = calloc(1, sizeof *e);
  strncpy(e->message, a->message, sizeof e->message - 1);
  return e;
}
static void error_destroy(XLA_FFI_Error_Destroy_Args *a) { destroyed++; free(a->error); }
static XLA_FFI_Error *stream_get(XLA_FFI_Stream_Get_Args *a) {
  if (stream_fails) { XLA_FFI_Error_Create_Args c = {0}; c.message = "no stream"; return error_create(&c); }
  a->stream = STREAM;
  return NULL;
}
static int get_ctx(void *s, void **c) { stream_seen = s; *c = CTX; return ctx_fails; }
static int push(void *c) { pushes += c == CTX; return 0; }
static int pop(void **c) { pops++; *c = CTX; return 0; }
static int sync_(void *s) { syncs += s == STREAM; return 0; }
static int dtoh(void *dst, uint64_t src, size_t n, void *s) {
  if (copy_fails || s != STREAM) return 1;
  memcpy(dst, (void *)(uintptr_t)src, n); return 0;
}
static int htod(uint64_t dst, const void *src, size_t n, void *s) {
  if (copy_fails || s != STREAM) return 1;
  memcpy((void *)(uintptr_t)dst, src, n); return 0;
}
static int flag_cb(void) { return flag_value; }
static void report_cb(int64_t t, double v) {
  if (n_logged < 16) { log_t[n_logged] = (int32_t)t; log_v[n_logged] = v; n_logged++; }
}

int harness_setup(int stream_f, int ctx_f, int copy_f, int flag) {
  stream_fails = stream_f; ctx_fails = ctx_f; copy_fails = copy_f; flag_value = flag;
  pushes = pops = syncs = destroyed = 0; n_logged = 0; stream_seen = NULL;
  alssa_bridge_register("cuda:cuStreamGetCtx", (void *)get_ctx);
  alssa_bridge_register("cuda:cuCtxPushCurrent_v2", (void *)push);
  alssa_bridge_register("cuda:cuCtxPopCurrent_v2", (void *)pop);
  alssa_bridge_register("cuda:cuStreamSynchronize", (void *)sync_);
  alssa_bridge_register("cuda:cuMemcpyDtoHAsync_v2", (void *)dtoh);
  alssa_bridge_register("cuda:cuMemcpyHtoDAsync_v2", (void *)htod);
  alssa_bridge_register("flag-key", (void *)flag_cb);
  return alssa_bridge_register("report-key", (void *)report_cb);
}
void harness_counts(int64_t *out) {
  out[0] = pushes; out[1] = pops; out[2] = syncs; out[3] = destroyed; out[4] = n_logged;
  out[5] = stream_seen == STREAM;
}
void harness_log(int32_t *t, double *v) {
  for (int64_t i = 0; i < n_logged; i++) { t[i] = log_t[i]; v[i] = log_v[i]; }
}

/* one call of a CUDA handler (flag: 0 args, 1 ret; report: 2 args, 0 rets) with attribute key */
int harness_call(int which, const char *key, int64_t n, int t_dtype, int v_dtype,
                 void *t_data, void *v_data, void *out_data, char *message) {
  static XLA_FFI_Api api;
  api.XLA_FFI_Error_Create = error_create;
  api.XLA_FFI_Error_Destroy = error_destroy;
  api.XLA_FFI_Stream_Get = stream_get;
  int64_t dims[1] = {n};
  XLA_FFI_Buffer t = {0}, v = {0}, out = {0};
  t.dtype = t_dtype; t.data = t_data; t.rank = 1; t.dims = dims;
  v.dtype = v_dtype; v.data = v_data; v.rank = 1; v.dims = dims;
  out.dtype = XLA_FFI_DataType_PRED; out.data = out_data; out.rank = 1; out.dims = dims;
  XLA_FFI_ArgType arg_types[2] = {XLA_FFI_ArgType_BUFFER, XLA_FFI_ArgType_BUFFER};
  XLA_FFI_RetType ret_types[1] = {XLA_FFI_RetType_BUFFER};
  void *flag_args[1] = {&t}, *report_args[2] = {&t, &v}, *rets[1] = {&out};
  XLA_FFI_ByteSpan name = {"key", 3}, value = {key, strlen(key)};
  XLA_FFI_ByteSpan *names[1] = {&name};
  XLA_FFI_AttrType attr_types[1] = {XLA_FFI_AttrType_STRING};
  void *attrs[1] = {&value};
  XLA_FFI_CallFrame cf;
  memset(&cf, 0, sizeof cf);
  cf.api = &api;
  cf.stage = XLA_FFI_ExecutionStage_EXECUTE;
  cf.args.size = which ? 2 : 1; cf.args.types = arg_types; cf.args.args = which ? report_args : flag_args;
  cf.rets.size = which ? 0 : 1; cf.rets.types = ret_types; cf.rets.rets = rets;
  cf.attrs.size = 1; cf.attrs.types = attr_types; cf.attrs.names = names; cf.attrs.attrs = attrs;
  XLA_FFI_Error *e = which ? alssa_bridge_report_cuda(&cf) : alssa_bridge_flag_cuda(&cf);
  if (!e) return 0;
  strncpy(message, e->message, 255);
  free(e);
  return 1;
}
"""


S32, F16, F32, F64 = 4, 10, 11, 12            # XLA_FFI_DataType codes (c_api.h)


@pytest.fixture(scope="module")
def cuda_harness():
    import ctypes

    from alssa_jax import toolchain

    include = jax.ffi.include_dir()
    path, _ = toolchain.compile_c(host_ffi.C_SOURCE + _CUDA_HARNESS, include_dirs=(include,),
                                  name="ffi-cuda-harness")
    lib = ctypes.CDLL(str(path))
    lib.harness_call.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int64, ctypes.c_int,
                                 ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                 ctypes.c_char_p]
    lib.harness_counts.argtypes = [ctypes.c_void_p]
    lib.harness_log.argtypes = [ctypes.c_void_p, ctypes.c_void_p]

    def call(which, n=2, *, t=None, v=None, out=None, key=None, t_dtype=S32, v_dtype=F32, fails=(0, 0, 0),
             flag=1):
        assert lib.harness_setup(*fails, flag) == 0
        message = ctypes.create_string_buffer(256)
        ptr = lambda a: None if a is None else a.ctypes.data
        key = key or ("report-key" if which else "flag-key")
        failed = lib.harness_call(which, key.encode(), n, t_dtype, v_dtype, ptr(t), ptr(v), ptr(out),
                                  message)
        counts = np.zeros(6, np.int64)
        lib.harness_counts(counts.ctypes.data)
        logged_t, logged_v = np.zeros(16, np.int32), np.zeros(16)
        lib.harness_log(logged_t.ctypes.data, logged_v.ctypes.data)
        k = int(counts[4])
        return (message.value.decode() if failed else None, dict(zip(
            ("pushes", "pops", "syncs", "destroyed", "logged", "stream"), counts.tolist())),
            list(zip(logged_t[:k].tolist(), logged_v[:k].tolist())))

    return call


@needs_bridge
def test_the_cuda_flag_handler_copies_the_flag_on_the_stream(cuda_harness):
    t = np.zeros(3, np.int32)
    for flag in (1, 0):
        out = np.full(3, 7, np.uint8)
        error, counts, _ = cuda_harness(0, 3, t=t, out=out, flag=flag)
        assert error is None
        np.testing.assert_array_equal(out, [flag] * 3)
        assert counts["pushes"] == counts["pops"] == 1 and counts["syncs"] == 1 and counts["stream"]
    out = np.full(3, 7, np.uint8)
    error, counts, _ = cuda_harness(0, 3, t=t, out=out, fails=(0, 0, 1))
    assert error == "alssa_jax: copying the flag to the GPU failed"
    assert counts["pushes"] == counts["pops"] == 1            # the context is popped on failure too


@needs_bridge
@pytest.mark.parametrize("dtype, code", [(np.float32, F32), (np.float64, F64)])
def test_the_cuda_report_handler_copies_then_reports_each_element(cuda_harness, dtype, code):
    t, v = np.asarray([4, 4], np.int32), np.asarray([1.5, 2.5], dtype)
    error, counts, logged = cuda_harness(1, 2, t=t, v=v, v_dtype=code)
    assert error is None and logged == [(4, 1.5), (4, 2.5)]
    assert counts["pushes"] == counts["pops"] == 1 and counts["syncs"] == 1 and counts["stream"]


@needs_bridge
def test_the_cuda_handlers_errors(cuda_harness):
    t, v, out = np.zeros(2, np.int32), np.zeros(2, np.float32), np.zeros(2, np.uint8)
    error, counts, logged = cuda_harness(1, 2, t=t, v=v, v_dtype=F16)         # refused
    assert error.startswith("alssa_jax: report takes int32 iterations") and not logged
    assert counts["pushes"] == 0
    error, counts, _ = cuda_harness(0, 2, t=t, out=out, fails=(1, 0, 0))
    assert error == "alssa_jax: XLA gave this call no CUDA stream" and counts["destroyed"] == 1
    assert counts["pushes"] == counts["pops"] == 0
    error, counts, _ = cuda_harness(1, 2, t=t, v=v, fails=(0, 1, 0))
    assert error == "alssa_jax: no CUDA context for this call's stream" and counts["pops"] == 0
    error, counts, logged = cuda_harness(1, 2, t=t, v=v, fails=(0, 0, 1))
    assert error == "alssa_jax: copying the report from the GPU failed" and not logged
    assert counts["pushes"] == counts["pops"] == 1
    error, _, _ = cuda_harness(0, 2, t=t, out=out, key="no-such-key")
    assert error == "alssa_jax: no flag registered under this key in this process"
