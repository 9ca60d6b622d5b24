"""alssa-tune end to end: every file written, bad configs exit 2, interrupts leave nothing."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import alssa_jax
from alssa_jax.cli import main
from alssa_jax.config import load_config

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "smoke.toml"
EXPECTED = {"config.toml", "result.json", "history.csv", "tables.md", "torques.png", "position.png",
            "position_error.png", "velocity.png", "velocity_error.png", "convergence.png"}


def _cli(*args, **kw):
    env = {**kw.pop("env", os.environ), "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "alssa_jax.cli", *args], capture_output=True,
                          text=True, env=env, cwd=kw.pop("cwd", ROOT), timeout=kw.pop("timeout", 300), **kw)


def test_smoke_run_writes_every_file(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["--config", str(SMOKE), "--out", str(out), "--quiet", "--set", "search.runs=2"]) == 0
    assert {p.name for p in out.iterdir()} == EXPECTED
    result = json.loads((out / "result.json").read_text())
    for key in ("best_gains", "best_objective", "best_iteration", "compile_seconds", "run_seconds",
                "device", "versions", "seed", "runs", "metrics"):
        assert key in result
    assert len(result["runs"]) == 2 and set(result["best_gains"]) == {"alpha", "beta", "k1", "k2", "k3", "k4"}
    assert result["best_objective"] == min(r["best_objective"] for r in result["runs"])
    tables = (out / "tables.md").read_text()
    assert "Table 3" in tables and "Table 4" in tables and "4.13e-05" in tables and "Optimisers" in tables
    history = (out / "history.csv").read_text().splitlines()
    assert history[0].startswith("optimizer,seed,iteration,best_J,median_J,alpha")
    assert len(history) == 1 + 2 * 6
    assert (out / "torques.png").read_bytes()[:4] == b"\x89PNG"
    printed = capsys.readouterr().out
    assert "best gains" in printed and "GFTSM" in printed
    # an existing DIR is not overwritten without --force
    assert main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    # --force replaces a DIR that alssa-tune wrote (its result.json is signed), and only that
    assert result["written_by"] == "alssa-tune"
    # (the same runs = 2: the search compiled above is reused)
    assert main(["--config", str(SMOKE), "--out", str(out), "--quiet", "--force", "--set", "search.runs=2"]) == 0
    assert {p.name for p in out.iterdir()} == EXPECTED and len(list(tmp_path.iterdir())) == 1


@pytest.mark.parametrize("setting, key", [
    ("search.population=0", "search.population"),
    ("sim.horizon=-1", "sim.horizon"),
    ("search.upper=[0.1,3,3,3,3,3]", "search.lower[0]"),
    ("search.bogus=1", "search.bogus"),
    ("sim.dt='fast'", "sim.dt"),
])
def test_bad_config_exits_2_with_one_line(tmp_path, capsys, setting, key):
    assert main(["--config", str(SMOKE), "--out", str(tmp_path / "x"), "--set", setting]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and key in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()


def test_missing_config_file_as_a_user_sees_it(tmp_path):
    proc = _cli("--config", str(tmp_path / "nope.toml"), timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"alssa-tune: error: config file not found: {tmp_path / 'nope.toml'}"]


def _start(out, *extra, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "alssa_jax.cli", "--config", str(SMOKE), "--out", str(out),
                             "--set", "search.iterations=100000", "--set", "sim.horizon=0.05",
                             "--set", "search.progress_every=1", *extra],
                            env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("twice", [False, True])
def test_ctrl_c_during_a_long_search_stops_it_within_a_second(tmp_path, twice):
    """Needs search.run_search(stop=) (engineer "opt"'s branch): the search itself ends, not the
    process. A second Ctrl-C (twice) ends it at once, still with 130 and nothing left."""
    out = tmp_path / "run"
    proc = _start(out, cwd=tmp_path)
    seen = ""
    while "it/s" not in seen:                # the compiled loop reports progress: it is searching
        ch = proc.stderr.read(1)
        assert ch, proc.communicate()
        seen += ch
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    if twice:
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "nothing was written" in err
    if not twice:
        assert "stopped at once" not in err      # the search stopped itself
    assert "Traceback" not in err and time.monotonic() - t0 < 5.0
    assert list(tmp_path.iterdir()) == []


def test_double_sigterm_during_compilation_exits_143_and_removes_every_folder(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    proc = _start(out, cwd=tmp_path)
    deadline = time.monotonic() + 120
    while not (tmp_path / "a" / "b").exists() or not any((tmp_path / "a" / "b").iterdir()):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)                     # the partial folder exists: the handlers are in place
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "Traceback" not in err and "pure virtual" not in err and "nothing was written" in err
    assert list(tmp_path.iterdir()) == []    # no DIR, no partial folder, no a/b it made


def test_trajectory_compiled_ahead_is_not_compiled_again(short_cfg):
    """Engine.compile_trajectory (what alssa-tune runs beside the search) leaves nothing for the
    trajectory call to compile."""
    import jax

    from alssa_jax.rollout import Engine

    engine = Engine(short_cfg)
    compiles = []
    listener = lambda event, secs, **kw: compiles.append(event) if "backend_compile" in event else None
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        engine.compile_trajectory("gftsm")
        ahead = len(compiles)
        traj = engine.trajectory("gftsm", {"alpha": 1.5, "beta": 0.3, "phi": 0.4, "gamma": 0.6})
        jax.block_until_ready(traj)
    finally:
        from jax._src import monitoring
        monitoring.unregister_event_duration_listener(listener)
    assert ahead >= 1 and len(compiles) == ahead


def test_overlapped_compile_gives_the_same_result(tmp_path, monkeypatch):
    """ALSSA_JAX_OVERLAP_COMPILE=1 (the trajectories compiled while the search runs, one after
    another or one thread a controller) writes the same gains and metrics as the sequential run."""
    from alssa_jax import cli

    results = {}
    for flag in ("0", "1", "1-side-by-side"):
        monkeypatch.setenv("ALSSA_JAX_OVERLAP_COMPILE", flag[0])
        monkeypatch.setattr(cli, "_compile_side_by_side", lambda: flag.endswith("side"))
        out = tmp_path / f"run{flag}"
        assert main(["--config", str(SMOKE), "--out", str(out), "--quiet",
                     "--set", "search.iterations=1", "--set", "sim.horizon=0.1",
                     "--set", "report.figures=false"]) == 0
        results[flag] = json.loads((out / "result.json").read_text())
    for flag in ("1", "1-side-by-side"):
        assert results["0"]["best_gains"] == results[flag]["best_gains"]
        assert results["0"]["metrics"] == results[flag]["metrics"]


def test_alssa_tune_does_not_load_glfw_evosax_or_scipy_and_outlives_a_closed_stdout(tmp_path):
    """MuJoCo's GL layer stays off (MUJOCO_GL=disable unless set): no glfw import, whose version
    check subprocess printed a BrokenPipeError traceback when a Ctrl-C ended alssa-tune first.
    An ALSSA run imports neither evosax (0.56 s) nor scipy.stats (1.5 s): their strategies and
    rank_sum load them. Its stdout is a pipe whose reader is gone (alssa-tune | head -1): the run
    still writes DIR, exits 0, and prints no traceback."""
    code = ("import sys; from alssa_jax.cli import main; "
            f"rc = main(['--config', {str(SMOKE)!r}, '--out', {str(tmp_path / 'run')!r}, '--quiet', "
            "'--set', 'search.iterations=1', '--set', 'sim.horizon=0.05', '--set', 'report.figures=false']); "
            "loaded = lambda p: any(m == p or m.startswith(p + '.') for m in sys.modules); "
            "assert rc == 0 and loaded('mujoco') and not loaded('glfw'), rc; "
            "assert not loaded('evosax') and not loaded('scipy.stats'), 'evosax/scipy.stats loaded'; "
            f"open({str(tmp_path / 'ok')!r}, 'w').write('ok')")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**env, "PYTHONPATH": str(ROOT)})
    proc.stdout.close()                      # the reader is gone before the first line
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0 and (tmp_path / "ok").read_text() == "ok", err[-2000:]
    assert "Traceback" not in err and (tmp_path / "run" / "result.json").is_file()


def test_import_alssa_jax_does_not_import_jax():
    """The public names load lazily, so alssa-tune's signal handlers are set before JAX loads."""
    code = ("import sys, alssa_jax; assert 'jax' not in sys.modules; "
            "from alssa_jax import Engine; assert 'jax' in sys.modules; print(Engine.__name__)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "Engine", done.stderr


def test_ctrl_c_while_importing_exits_130_without_a_traceback(tmp_path):
    out = tmp_path / "run"
    proc = _start(out, cwd=tmp_path)
    time.sleep(0.3)                          # python is starting or JAX is loading
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode in (130, -signal.SIGINT), err   # -2: before Python ran a line of ours
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("cores, lanes32, paper32, paper64", [
    (2, 8, 2 * 1.12, 4 * 1.3),        # the AMD EPYC: 30 rollouts in 2 rounds (float32), 4 (float64)
    (2, 16, 1 * 1.46, 2 * 1.48),      # the Intel Xeon, AVX-512
    (16, 16, 1.12, 1.3),              # a GPU host's 16 cores: one round, of the narrower calls
    (2, 0, 15 * 1.2, 15 * 1.49)])     # no SIMD: 15 rollouts a core
def test_the_estimate_counts_native_rounds_of_the_hosts_lanes_and_cores(monkeypatch, cores, lanes32,
                                                                        paper32, paper64):
    """The first line's native estimate: iterations x steps x rounds (lanes x cores rollouts a
    round) x a round's measured time, at the lanes lanes_for picks for the 30 rollouts; the
    paper's protocol is 5e6 steps."""
    from alssa_jax import auto, cli, jaxpr_to_c

    monkeypatch.delenv("ALSSA_JAX_NATIVE_LANES", raising=False)
    monkeypatch.setattr(auto, "host_cores", lambda: cores)
    monkeypatch.setattr(jaxpr_to_c, "default_lanes",
                        lambda dtype: lanes32 * 4 // np.dtype(dtype).itemsize)
    paper = load_config(os.path.join(ROOT, "configs", "paper.toml"))
    for precision, want_us in (("float32", paper32), ("float64", paper64)):
        cfg = paper.replace(sim=dataclasses.replace(paper.sim, backend="chain", executor="native",
                                                    precision=precision))
        seconds, where = cli._estimate_seconds(cfg)
        assert seconds == pytest.approx(5e6 * want_us * 1e-6) and where == f"on this host's {cores} cores"
    scan = paper.replace(sim=dataclasses.replace(paper.sim, backend="chain", executor="scan",
                                                 precision="float32"))
    assert cli._estimate_seconds(scan) == (paper.arm_steps() / cli.CPU_ARM_STEPS_PER_S[("chain", "scan", "float32")],
                                           "on a 2-core CPU")
    kernel = paper.replace(sim=dataclasses.replace(paper.sim, backend="chain", executor="kernel",
                                                   precision="float32"))
    monkeypatch.setattr(auto, "platform", lambda: "gpu")
    assert cli._estimate_seconds(kernel) == (pytest.approx(5e6 * 6.5e-6), "on an H100")


def test_an_unusable_cache_is_one_warning_line_and_leaves_no_temporary_folder(tmp_path):
    """ALSSA_JAX_CACHE under a file: one `alssa-tune: warning:` line (not Python's file:line and
    source line), the run goes on, and the temporary folders it used instead are gone at exit."""
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    env = {**os.environ, "ALSSA_JAX_CACHE": str(blocker / "cache"), "TMPDIR": str(scratch)}
    proc = _cli("--config", str(SMOKE), "--out", str(tmp_path / "run"), "--quiet",
                "--set", "search.iterations=2", "--set", "sim.horizon=0.05", env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    warned = [line for line in proc.stderr.splitlines() if "cannot be used" in line]
    assert len(warned) == 1 and warned[0].startswith("alssa-tune: warning: alssa_jax: cache directory")
    assert "UserWarning" not in proc.stderr and "writable_dir(" not in proc.stderr
    assert {p.name for p in (tmp_path / "run").iterdir()} == EXPECTED
    assert list(scratch.iterdir()) == []


def test_version_is_one_line_on_stdout_even_for_a_reader_that_is_gone():
    done = _cli("--version")
    assert done.returncode == 0 and done.stderr == ""
    line = done.stdout.strip()
    assert "\n" not in line and line.startswith(f"alssa-tune {alssa_jax.__version__} (jax ")
    # the reader closed before the first byte (alssa-tune --version | head -c 0): no traceback
    proc = subprocess.Popen([sys.executable, "-m", "alssa_jax.cli", "--version"], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()
    assert proc.wait(timeout=60) == 0
    assert proc.stderr.read() == b""


@pytest.mark.parametrize("args, named", [
    (["--conifg", str(SMOKE)], "unknown option --conifg (did you mean --config?)"),
    (["--config", str(SMOKE), "--qiet"], "unknown option --qiet (did you mean --quiet?)"),
    (["--config", str(SMOKE), "-x"], "unknown option -x (see"),
])
def test_a_mistyped_option_is_named_before_a_missing_one(args, named):
    done = _cli(*args)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and named in done.stderr, done.stderr
