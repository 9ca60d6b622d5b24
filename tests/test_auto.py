"""sim.backend / executor / precision = "auto": the host's fastest validated path, explicit wins,
the final evaluation in float64, the choice printed and written to result.json."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from alssa_jax import auto, native_rollout, toolchain
from alssa_jax.cli import main
from alssa_jax.config import Config, ConfigError, ScenariosConfig, SearchConfig, SimConfig, load_config
from alssa_jax.rollout import get_engine

from conftest import HOST_RESOLVE

SMOKE = Path(__file__).resolve().parents[1] / "configs" / "smoke.toml"


@pytest.fixture
def host(monkeypatch):
    """The real resolution (conftest pins the suite to the reference path), on a chosen host:
    host("cpu" | "gpu", compiler=True | False, cores=2, lanes=8) (lanes: float32 rollouts a
    native vector call runs; float64 half as many)."""
    monkeypatch.setattr(auto, "resolve", HOST_RESOLVE)
    monkeypatch.delenv("CC", raising=False)

    def use(platform: str, compiler: bool = True, cores: int = 2, lanes: int = 8):
        monkeypatch.setattr(jax, "default_backend", lambda: platform)
        monkeypatch.setattr(toolchain.shutil, "which",
                            lambda name: f"/usr/bin/{name}" if compiler else None)
        monkeypatch.setattr(auto, "host_cores", lambda: cores)
        monkeypatch.setattr(auto, "native_lanes", lambda precision, rollouts=None:
                            lanes if precision == "float32" else lanes // 2)

    return use


def sim_of(cfg):
    return cfg.sim.backend, cfg.sim.executor, cfg.sim.precision


def test_defaults_are_auto_and_other_values_are_refused():
    assert sim_of(Config()) == ("auto", "auto", "auto")
    with pytest.raises(ConfigError, match=r"sim.precision: allowed 'auto', 'float64', 'float32'"):
        SimConfig(precision="half")
    with pytest.raises(ConfigError, match=r"sim.executor: allowed 'auto', 'scan'"):
        SimConfig(executor="fast")


def test_cpu_with_a_compiler_is_chain_native_float32_and_evaluates_in_float64(host):
    host("cpu", compiler=True)
    cfg, why = auto.resolve(Config())
    assert sim_of(cfg) == ("chain", "native", "float32")
    assert (why.backend, why.executor, why.precision) == sim_of(cfg)
    assert "C compiler (/usr/bin/cc)" in why.reason and "float32 search" in why.reason
    assert sim_of(auto.evaluation_config(Config())) == ("chain", "native", "float64")
    f64 = Config(sim=SimConfig(precision="float64"))     # an explicit float64 search evaluates itself
    assert auto.evaluation_config(f64) == auto.resolve(f64)[0]


def test_cpu_without_a_compiler_is_chain_scan_float32(host):
    host("cpu", compiler=False)
    cfg, why = auto.resolve(Config())
    assert sim_of(cfg) == ("chain", "scan", "float32")
    assert "without a C compiler" in why.reason
    assert sim_of(auto.evaluation_config(Config())) == ("chain", "scan", "float64")


def test_gpu_is_chain_kernel_float32_and_evaluates_in_float64_in_c_on_the_host(host):
    host("gpu")
    cfg, why = auto.resolve(Config())
    assert sim_of(cfg) == ("chain", "kernel", "float32") and "GPU" in why.reason
    assert sim_of(auto.evaluation_config(Config())) == ("chain", "native", "float64")
    # an explicit scan search evaluates on the scan, as on a CPU
    scan = Config(sim=SimConfig(executor="scan"))
    assert sim_of(auto.evaluation_config(scan)) == ("chain", "scan", "float64")


def test_a_gpu_host_searches_a_batch_that_fits_one_round_of_its_lanes_in_native_c(host):
    """On a GPU host, a search whose rollouts an iteration fit one round of native C (lanes x
    cores) runs native on the host; a larger one, or one without a C compiler, the kernel; a
    compile-only build (building_for) always builds the kernel."""
    from alssa_jax._platform import building_for

    host("gpu", cores=16, lanes=16)                     # 256 float32 rollouts a round
    cfg, why = auto.resolve(Config())                   # the paper's 30
    assert sim_of(cfg) == ("chain", "native", "float32")
    assert "30 rollouts an iteration fit one round" in why.reason and "16 cores x 16 lanes" in why.reason
    assert sim_of(auto.evaluation_config(Config())) == ("chain", "native", "float64")
    assert auto.native_fits_one_round(Config(), "float32") == (30, 256, True)
    for big in (Config(search=SearchConfig(population=257)),
                Config(search=SearchConfig(runs=9)),                        # 9 x 30 = 270
                Config(scenarios=ScenariosConfig(count=64))):               # the robust protocol
        cfg, why = auto.resolve(big)
        assert sim_of(cfg) == ("chain", "kernel", "float32")
        assert "more than one round of compiled C on this host's cores holds: 256" in why.reason
    assert sim_of(auto.resolve(Config(search=SearchConfig(population=256)))[0])[1] == "native"
    # explicit float64: half the lanes, so 128 a round
    assert sim_of(auto.resolve(Config(sim=SimConfig(precision="float64")))[0]) == ("chain", "native", "float64")
    assert sim_of(auto.resolve(Config(sim=SimConfig(precision="float64"),
                                      search=SearchConfig(population=129)))[0])[1] == "kernel"
    assert sim_of(auto.resolve(Config(sim=SimConfig(executor="kernel")))[0])[1] == "kernel"
    with building_for("gpu"):
        assert sim_of(auto.resolve(Config())[0]) == ("chain", "kernel", "float32")
    host("gpu", cores=16, lanes=16, compiler=False)
    cfg, why = auto.resolve(Config())
    assert sim_of(cfg) == ("chain", "kernel", "float32") and "no C compiler" in why.reason
    host("gpu", cores=16, lanes=0)                      # no SIMD: scalar C, no round to fill
    assert sim_of(auto.resolve(Config())[0])[1] == "kernel"


def test_gpu_without_a_compiler_evaluates_in_float64_on_the_scan(host):
    host("gpu", compiler=False)
    assert sim_of(auto.evaluation_config(Config())) == ("chain", "scan", "float64")


@pytest.mark.parametrize("platform", ["cpu", "gpu"])
@pytest.mark.parametrize("explicit, expected", [
    ({"precision": "float32"}, {"cpu": ("chain", "native", "float32"), "gpu": ("chain", "kernel", "float32")}),
    ({"backend": "mjx"}, {"cpu": ("mjx", "scan", "float64"), "gpu": ("mjx", "scan", "float64")}),
    ({"executor": "scan"}, {"cpu": ("chain", "scan", "float32"), "gpu": ("chain", "scan", "float32")}),
    ({"backend": "mjx", "executor": "scan", "precision": "float32"},
     {"cpu": ("mjx", "scan", "float32"), "gpu": ("mjx", "scan", "float32")}),
])
def test_an_explicit_value_always_wins(host, platform, explicit, expected):
    host(platform)
    cfg, why = auto.resolve(Config(sim=SimConfig(**explicit)))
    assert sim_of(cfg) == expected[platform]
    if len(explicit) == 3:
        assert why.reason == "explicit"
    else:
        assert "explicit " + ", ".join(f"{k} = {v}" for k, v in explicit.items()) in why.reason


def test_gradient_refinement_gets_the_differentiable_scan(host):
    host("cpu")
    cfg, why = auto.resolve(Config(search=SearchConfig(refine_steps=3)))
    assert sim_of(cfg) == ("chain", "scan", "float32") and "refine_steps" in why.reason


def test_an_auto_config_and_its_resolution_share_one_engine(host):
    host("cpu")
    a = Config(sim=SimConfig(horizon=0.05))
    b = Config(sim=SimConfig(horizon=0.05, backend="chain", executor="native", precision="float32"))
    engine = get_engine(a)
    assert engine is get_engine(b)
    assert sim_of(engine.cfg) == ("chain", "native", "float32")
    assert engine.resolution.executor == "native"


def test_cli_prints_the_choice_and_writes_it_to_result_json(host, tmp_path, capsys):
    host("cpu", compiler=False)
    out = tmp_path / "run"
    assert main(["--config", str(SMOKE), "--out", str(out), "--quiet", "--set", "sim.horizon=0.03",
                 "--set", "search.population=3", "--set", "search.iterations=2",
                 "--set", "report.figures=false"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].startswith("alssa-tune: sim: backend = chain, executor = scan, precision = float32 (")
    result = json.loads((out / "result.json").read_text())
    assert result["resolved"]["executor"] == "scan" and result["resolved"]["precision"] == "float32"
    assert "without a C compiler" in result["resolved"]["reason"]
    assert result["precision"] == "float32"
    assert result["evaluation"] == {"backend": "chain", "executor": "scan", "precision": "float64",
                                    "platform": "cpu"}
    assert sim_of(load_config(out / "config.toml")) == ("chain", "scan", "float32")   # reproducible


def test_an_unusable_cache_dir_warns_once_and_the_run_goes_on(monkeypatch, tmp_path):
    """A cache root that cannot be created (its parent is a file): one warning, then a temporary
    directory; the native C still compiles and runs."""
    import warnings

    import jax.numpy as jnp
    import numpy as np

    from alssa_jax import cache

    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv("ALSSA_JAX_CACHE", str(blocker / "cache"))
    monkeypatch.setattr(cache, "_WARNED", set())
    with warnings.catch_warnings(record=True) as caught, jax.enable_x64(True):
        warnings.simplefilter("always")
        fn = native_rollout.load(jax.make_jaxpr(lambda x: jnp.exp(x) * 3.0)(jnp.zeros(2)))
        again = cache.writable_dir("native")
    assert [str(w.message) for w in caught if "cannot be used" in str(w.message)] == [
        f"alssa_jax: cache directory {blocker / 'cache'} cannot be used (Not a directory); "
        "compiled code is kept in a temporary directory and not reused by the next run "
        "(set ALSSA_JAX_CACHE to a writable directory)"]
    assert fn.path.parent == again and blocker not in fn.path.parents
    np.testing.assert_allclose(fn(np.asarray([[0.0, 1.0]])), [[3.0, 3.0 * np.e]], rtol=1e-15)


def test_a_second_load_finds_the_shared_object_without_emitting_the_c(monkeypatch, tmp_path):
    """The jaxpr-keyed index: a second run skips the C emission (seconds for a 10 s trajectory);
    a stale index entry (its .so gone) is emitted and compiled again."""
    import jax.numpy as jnp

    from alssa_jax import jaxpr_to_c

    monkeypatch.setenv("ALSSA_JAX_CACHE", str(tmp_path))
    closed = jax.make_jaxpr(lambda x: jnp.sin(x) * 5.0)(jnp.zeros(3))
    first = native_rollout.load(closed)
    emit = jaxpr_to_c.emit_c
    monkeypatch.setattr(jaxpr_to_c, "emit_c", lambda *a, **k: pytest.fail("emitted again"))
    assert native_rollout.load(closed).path == first.path
    first.path.unlink()
    monkeypatch.setattr(jaxpr_to_c, "emit_c", emit)
    again = native_rollout.load(closed)
    assert again.path == first.path and again.compile_seconds > 0.0


def test_gpu_with_a_broken_toolchain_evaluates_on_the_scan(host, monkeypatch):
    """A compiler that cannot build the OpenMP probe keeps the GPU evaluation on the scan."""
    host("gpu")
    monkeypatch.setattr(toolchain, "CFLAGS", (*toolchain.CFLAGS, "-fno-such-flag-x"))
    toolchain._toolchain_id.cache_clear()                 # the flags are part of the toolchain id
    try:
        assert not native_rollout.toolchain_works()
        assert sim_of(auto.evaluation_config(Config())) == ("chain", "scan", "float64")
    finally:
        monkeypatch.undo()
        toolchain._toolchain_id.cache_clear()
    assert native_rollout.toolchain_works()


def test_default_device_cpu_on_a_gpu_host_resolves_and_traces_for_the_cpu(host):
    """On a GPU host, work inside `jax.default_device(cpu)` runs on the CPU: the config resolves
    for it (native C, not the Triton kernel) and the chain assembles as on a CPU; in a thread
    without the context (JAX's is thread-local), and after it, the GPU again."""
    import threading

    from alssa_jax import chain
    from alssa_jax._platform import trace_platform

    host("gpu")
    assert trace_platform() == "gpu" and chain._stack_mode() == "concat"
    for device in (jax.devices("cpu")[0], "cpu"):
        with jax.default_device(device):
            assert trace_platform() == "cpu" and chain._stack_mode() == "dus"
            assert sim_of(auto.resolve(Config())[0]) == ("chain", "native", "float32")
            seen = []
            thread = threading.Thread(target=lambda: seen.append(trace_platform()))
            thread.start()
            thread.join()
            assert seen == ["gpu"]
    assert trace_platform() == "gpu"
    assert sim_of(auto.resolve(Config())[0]) == ("chain", "kernel", "float32")


def test_building_for_gpu_traces_the_gpu_program_on_this_host(host):
    """_platform.building_for("gpu") (compile-only GPU builds on a CPU host): the config resolves
    as on a GPU, the chain assembles with concat, the kernel metrics_fn is Triton (no interpreter)."""
    from alssa_jax import chain
    from alssa_jax._platform import building_for, trace_platform
    from alssa_jax.fused_rollout import make_metrics_fn

    host("cpu")
    engine = get_engine(Config(sim=SimConfig(horizon=0.01, backend="chain", executor="kernel",
                                             precision="float32")))
    with building_for("gpu"):
        assert trace_platform() == "gpu"
        assert sim_of(auto.resolve(Config())[0]) == ("chain", "kernel", "float32")
        assert chain._stack_mode() == "concat"
        fn = make_metrics_fn(engine.plant, engine.controllers["gftsm"], engine.task, engine.cfg)
        gains = engine.gains("gftsm", jax.numpy.ones((2, 4)))
        scen = jax.tree_util.tree_map(lambda x: jax.numpy.broadcast_to(x, (2, *x.shape)), engine.scenario())
        text = jax.jit(fn).trace(gains, scen).lower(lowering_platforms=("cuda",)).as_text()
        assert text.count("__gpu$xla.gpu.triton") == 1
    assert trace_platform() == "cpu" and chain._stack_mode() == "dus"
    assert sim_of(auto.resolve(Config())[0])[1] in ("native", "scan")
    with pytest.raises(ValueError, match="building_for: allowed cpu or gpu, got 'tpu'"):
        with building_for("tpu"):
            pass


def test_a_run_whose_programs_all_run_on_the_host_needs_no_accelerator_backend(host, monkeypatch):
    """host_only: a native search (explicit, or auto fitting one round of C: the GPU host's
    choice) with an accelerator plugin installed and JAX's backends not started yet needs only
    the CPU backend; anything that may use the accelerator, or a user's own JAX_PLATFORMS, keeps
    JAX's default."""
    host("gpu", cores=16, lanes=16)
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    monkeypatch.delenv("ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE", raising=False)
    if jax.config.jax_platforms:
        pytest.skip(f"this process's JAX was started with jax_platforms = {jax.config.jax_platforms}")
    monkeypatch.setattr(auto, "accelerator_plugins", lambda: ("xla_cuda12",))
    monkeypatch.setattr(auto, "_backends_started", lambda: False)
    monkeypatch.setattr(auto, "_c_toolchain_works", lambda: True)
    why = auto.host_only(Config())
    assert "30 rollouts an iteration fit one round of compiled C on this host's 16 cores x 16 lanes" in why
    assert "(xla_cuda12) are not started" in why
    assert "sim.executor = native" in auto.host_only(Config(sim=SimConfig(executor="native"),
                                                           search=SearchConfig(population=4096)))
    for uses_the_gpu in (Config(sim=SimConfig(executor="kernel")), Config(sim=SimConfig(executor="scan")),
                         Config(sim=SimConfig(backend="mjx")),
                         Config(scenarios=ScenariosConfig(count=64)),      # more than a round: the kernel
                         Config(search=SearchConfig(refine_steps=5)),      # the differentiable scan
                         Config(search=SearchConfig(devices=0))):          # a mesh over the devices
        assert auto.host_only(uses_the_gpu) is None, uses_the_gpu
    monkeypatch.setattr(auto, "_c_toolchain_works", lambda: False)
    assert auto.host_only(Config()) is None
    monkeypatch.setattr(auto, "_c_toolchain_works", lambda: True)
    monkeypatch.setenv("JAX_PLATFORMS", "cuda,cpu")                        # the user chose
    assert auto.host_only(Config()) is None
    monkeypatch.delenv("JAX_PLATFORMS")
    monkeypatch.setenv("ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE", "1")
    assert auto.host_only(Config()) is None
    monkeypatch.delenv("ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE")
    monkeypatch.setattr(auto, "_backends_started", lambda: True)           # too late to choose
    assert auto.host_only(Config()) is None
    monkeypatch.setattr(auto, "_backends_started", lambda: False)
    monkeypatch.setattr(auto, "accelerator_plugins", lambda: ())           # a CPU-only install
    assert auto.host_only(Config()) is None


# A PJRT plugin as JAX discovers one (a `jax_plugins` namespace module): starting its backend
# writes a mark, then fails, as CUDA would without a device.
_FAKE_PLUGIN = """
import os

def initialize():
    from jax._src import xla_bridge

    def start():
        open(os.environ["ALSSA_TEST_ACCEL_MARK"], "w").write("started")
        raise RuntimeError("no device")

    xla_bridge.register_backend_factory("alssa_test_accel", start, priority=500)
"""


def test_alssa_tune_does_not_start_an_accelerator_backend_that_its_run_will_not_use(tmp_path):
    """With an accelerator plugin installed, alssa-tune's native smoke run never starts its
    backend (JAX alone does: the control) and says why; the files are written as usual."""
    plugin = tmp_path / "plugins" / "jax_plugins" / "alssa_test_accel"
    plugin.mkdir(parents=True)
    (plugin / "__init__.py").write_text(_FAKE_PLUGIN)
    root = Path(__file__).resolve().parents[1]
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "ALSSA_JAX_NATIVE_ON_DEFAULT_DEVICE")}
    env.update(PYTHONPATH=os.pathsep.join([str(tmp_path / "plugins"), str(root)]))
    control = dict(env, ALSSA_TEST_ACCEL_MARK=str(tmp_path / "control-mark"))
    subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=control, cwd=tmp_path,
                   capture_output=True, timeout=120, check=True)
    assert (tmp_path / "control-mark").read_text() == "started"      # the plugin is live
    run = subprocess.run([sys.executable, "-m", "alssa_jax.cli", "--config", str(SMOKE), "--out",
                          str(tmp_path / "out"), "--quiet"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, env=dict(env, ALSSA_TEST_ACCEL_MARK=str(tmp_path / "mark")))
    assert run.returncode == 0, run.stderr[-3000:]
    assert not (tmp_path / "mark").exists()
    assert "JAX's accelerator plugins (alssa_test_accel) are not started" in run.stdout
    result = json.loads((tmp_path / "out" / "result.json").read_text())
    assert result["resolved"]["executor"] == "native" and result["platform"] == "cpu"
    assert "are not started" in result["resolved"]["reason"]
