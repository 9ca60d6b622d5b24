"""A corpus of bad inputs run against alssa-tune and the Python API (issue 10).

    python tests/corpus.py [--signals] [--runs] [-v]

Every probe is one bad (or borderline) input: a config file, a `--set` value, a command-line
argument, an `--out` path, an API call, or (with --signals) a signal sent to a running alssa-tune;
(with --runs) a real run whose every candidate diverges. A probe fails if it ends in a traceback,
if a bad input is silently accepted (or a borderline one refused), if the message is not one line
naming the input, or if a file outside the run's own is lost or left behind. Prints one line per
failure and a count; exits 1 if any probe failed.

CLI probes that fail at validation run in-process (`cli.main([...])`) with the run itself replaced
by a stub, so the default corpus takes seconds; --signals and --runs start real runs (minutes).
`tests/test_bad_inputs.py` runs a parametrised subset of these probes in the test suite.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:         # `python tests/corpus.py` from a checkout
    sys.path.insert(0, str(ROOT))

import alssa_jax as aj  # noqa: E402
from alssa_jax import cli  # noqa: E402
from alssa_jax.config import ConfigError  # noqa: E402

SMOKE = ROOT / "configs" / "smoke.toml"
SENTINEL = "precious.txt"


class Accepted(Exception):
    """Raised by the stub run: the CLI accepted the input and started the work."""


def _stub_run(cfg, out, quiet, stop=None, **options):
    raise Accepted()


@dataclass
class Probe:
    """One input and what must happen. expect: "error" (one line naming `needle`, exit 2),
    "accepted" (the run starts; first line names the config and the estimate), "raises" (API: an
    exception of type `exc` whose one-line message contains `needle`)."""
    name: str
    expect: str
    needle: str = ""
    args: list[str] = field(default_factory=list)          # CLI arguments after --config
    config: bytes | None = None                            # config file content (None: smoke)
    config_path: str | None = None                         # or an existing path instead
    setup: Callable[[Path], None] | None = None            # prepares the sandbox
    call: Callable[[], object] | None = None               # API probe
    exc: type | tuple = ()
    code: int = 2


def _one_line(text: str) -> bool:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return len(lines) == 1


def _files(folder: Path) -> dict:
    return {p.relative_to(folder): (p.read_bytes() if p.is_file() and not p.is_symlink() else None)
            for p in sorted(folder.rglob("*"))}


def run_cli_probe(probe: Probe, sandbox: Path) -> str | None:
    """Run one CLI probe in-process in sandbox (the cwd); None if it behaved, else why not."""
    (sandbox / SENTINEL).write_text("do not lose me")
    work = sandbox / "work"
    work.mkdir()
    (work / SENTINEL).write_text("nor me")
    if probe.config_path is not None:
        config = probe.config_path
    else:
        cfg_file = work / "c.toml"
        cfg_file.write_bytes(SMOKE.read_bytes() if probe.config is None else probe.config)
        config = str(cfg_file)
    if probe.setup is not None:
        probe.setup(sandbox)
    before = _files(sandbox)
    argv = ["--config", config, *(probe.args if "--out" in probe.args
                                  else [*probe.args, "--out", str(sandbox / "out")]), "--quiet"]
    out, err = io.StringIO(), io.StringIO()
    real_run, cwd = cli._run, os.getcwd()
    cli._run = _stub_run
    accepted, rc, tb = False, None, None
    try:
        os.chdir(work)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = cli.main(argv)
    except Accepted:
        accepted = True
    except SystemExit as exc:
        rc = exc.code
    except BaseException:
        tb = traceback.format_exc()
    finally:
        cli._run = real_run
        os.chdir(cwd)
    after = _files(sandbox)
    lost = [str(k) for k, v in before.items() if k not in after or after[k] != v]
    new = [str(k) for k in after if k not in before]
    if tb is not None:
        return "traceback: " + tb.strip().splitlines()[-1]
    if lost:
        return f"files lost or changed: {lost}"
    if new:
        return f"files left behind: {new}"
    text = err.getvalue()
    if probe.expect == "accepted":
        first = out.getvalue().splitlines()[:1]
        if not accepted:
            return f"refused (rc {rc}): {text.strip()}"
        if not first or config not in first[0] or "estimate" not in first[0]:
            return f"first line does not name the config and the estimate: {first}"
        return None
    if accepted:
        return "silently accepted"
    if rc != probe.code:
        return f"exit {rc}, expected {probe.code}: {text.strip()[:200]}"
    if not _one_line(text) or not text.startswith("alssa-tune: error:"):
        return f"not one 'alssa-tune: error:' line: {text!r}"
    if probe.needle and probe.needle not in text:
        return f"message does not name {probe.needle!r}: {text.strip()}"
    return None


def run_api_probe(probe: Probe) -> str | None:
    try:
        probe.call()
    except probe.exc as exc:
        msg = str(exc)
        if "\n" in msg.strip():
            return f"message is not one line: {msg!r}"
        if probe.needle and probe.needle not in msg:
            return f"message does not name {probe.needle!r}: {msg}"
        return None
    except BaseException:
        return "traceback: " + traceback.format_exc().strip().splitlines()[-1]
    return "silently accepted"


def run_probe(probe: Probe) -> str | None:
    if probe.call is not None:
        return run_api_probe(probe)
    with tempfile.TemporaryDirectory(prefix="alssa-corpus-") as d:
        return run_cli_probe(probe, Path(d))


# -- the probes ---------------------------------------------------------------------------------

INT_KEYS = ["search.population", "search.iterations", "search.runs", "search.seed",
            "search.progress_every", "search.devices", "sim.unroll", "sim.kernel_lanes",
            "gftsm.q0", "gftsm.p0", "gftsm.q", "gftsm.p"]
BAD_INTS = ["-1", "99999999999999999999", "1.5", "'x'", "true", "[1]"]
FLOAT_KEYS = ["sim.horizon", "sim.dt", "sim.divergence_threshold", "plant.model_scale",
              "plant.viscous_friction", "plant.coulomb_friction", "plant.disturbance_amplitude",
              "task.steady_state_start", "tsm.lam", "tsm.a1", "tsm.a2", "tsm.gamma", "tsm.eps_n",
              "tsm.rbf_width", "gftsm.singularity_guard", "search.w_max", "search.b0", "search.k0"]
BAD_FLOATS = ["'x'", "inf", "nan", "[1, 2]", "true", "-1"]
STRING_KEYS = ["sim.integrator", "sim.backend", "sim.executor", "sim.precision",
               "search.controller", "search.optimizer"]
BAD_STRINGS = ["'bogus'", "1", "[]"]

TWO_JOINT_MJCF = b"""<mujoco><worldbody><body><joint type="hinge"/><geom size="0.1"/>
<body><joint type="hinge"/><geom size="0.1"/></body></body></worldbody></mujoco>"""
SLIDE_MJCF = b"<mujoco><worldbody>" + b"".join(
    b'<body><joint type="slide"/><geom size="0.1"/>' for _ in range(6)) + b"</body>" * 6 + \
    b"</worldbody></mujoco>"


def _write(name: str, content: bytes) -> Callable[[Path], None]:
    def setup(sandbox: Path) -> None:
        (sandbox / "work" / name).write_bytes(content)
    return setup


def _setting(key: str, raw: str, needle: str | None = None) -> Probe:
    return Probe(f"--set {key}={raw}", "error", needle or key, args=["--set", f"{key}={raw}"])


def cli_probes() -> list[Probe]:
    p: list[Probe] = []
    p += [_setting(k, v) for k in INT_KEYS for v in BAD_INTS]
    p += [_setting(k, v) for k in FLOAT_KEYS for v in BAD_FLOATS]
    p += [_setting(k, v) for k in STRING_KEYS for v in BAD_STRINGS]
    p += [_setting(*kv) for kv in [
        ("search.optimizers", "['pso2']"), ("search.optimizers", "['alssa', 'alssa']"),
        ("report.baselines", "['pid']"),
        ("report.figures", "1"), ("sim.disable_constraints", "'yes'"),
        ("plant.armature", "[0.1]"), ("plant.armature", "-1"),
        ("search.lower", "[1, 1]"), ("search.upper", "0.05", "search.lower[0]"),
        ("search.lower", "[-1, 0.1, 0.1, 0.1, 0.1, 0.1]", "search.lower[0]"),
        ("search.lower", "[0.1, 0.1, -1, 0.1, 0.1, 0.1]", "search.lower[2]"),
        ("search.lower", "[0, 0.1, 0.1, 0.1, 0.1, 0.1]", "search.lower[0]"),
        ("gains.alssa_rbftsm.alpha", "-1"), ("gains.alssa_rbftsm.k1", "-0.5"),
        ("gains.alssa_rbftsm.zeta", "1"), ("gains.pid.alpha", "1", "gains.pid"),
        ("gains.alssa_rbftsm", "3"), ("gains.gftsm.phi", "'x'"),
        ("sim.horizon.x", "1", "sim.horizon"), ("nosection.key", "1", "nosection"),
        ("sim.horizn", "1"), ("tsm.rbf_centres", "[]"), ("tsm.adaptation_sign", "0.5"),
        ("gftsm.q0", "5"), ("gftsm.q", "7"), ("search.w_min", "0.95", "search.w_max"),
        ("sim.horizon", "1e9"), ("sim.dt", "1e-12", "sim.horizon"),
        ("sim.horizon", "0.002"), ("sim.horizon", "1e400"),
        ("search.population", "1000000000"), ("search.iterations", "1000000000"),
        ("search.runs", "1000000000"), ("sim.unroll", "1000000"),
        ("plant.model", "'/etc/passwd'"), ("plant.model", "'/nonexistent.xml'"),
        ("plant.model", "'/tmp'"), ("plant.model", "3"),
    ]]
    p += [
        Probe("--set without =", "error", "--set", args=["--set", "sim.horizon"]),
        Probe("--set without section", "error", "--set", args=["--set", "horizon=1"]),
        Probe("--set =3", "error", "--set", args=["--set", "=3"]),
        Probe("--set sim.=3", "error", "--set", args=["--set", "sim.=3"]),
        Probe("--seed 2**63", "error", "search.seed", args=["--seed", "9223372036854775808"]),
        Probe("--seed -5", "error", "search.seed", args=["--seed", "-5"]),
        Probe("population x iterations too large", "error", "arm-steps",
              args=["--set", "search.population=100000", "--set", "search.iterations=1000000"]),
        Probe("--seed abc", "error", "--seed", args=["--seed", "abc"]),
        Probe("cma_es with one candidate", "error", "search.population",
              args=["--set", "search.optimizers=['alssa', 'cma_es']", "--set", "search.population=1"]),
        Probe("de with three candidates", "error", "search.population",
              args=["--set", "search.optimizer='de'", "--set", "search.population=3"]),
        Probe("held-out grid over its cap", "error", "scenarios.heldout_points",
              args=["--set", "scenarios.count=4", "--set", "scenarios.heldout=true", "--set",
                    "scenarios.model_scale=[0.5, 1.5]", "--set", "scenarios.heldout_points=2"]),
        Probe("seed 2**31-1 with runs 2", "error", "search.seed",
              args=["--seed", "2147483647", "--set", "search.runs=2"]),
        Probe("seed 2**63-1 with runs 2", "error", "search.seed",
              args=["--set", "search.seed=9223372036854775807", "--set", "search.runs=2"]),
        Probe("unknown option", "error", "--bogus", args=["--bogus"]),
        Probe("mistyped option", "error", "did you mean --quiet?", args=["--qiet"]),
        Probe("search.devices 4 on 1 device", "error", "search.devices",
              args=["--set", "search.devices=4"]),
        Probe("2-joint MJCF", "error", "plant.model", args=["--set", "plant.model='two.xml'"],
              setup=_write("two.xml", TWO_JOINT_MJCF)),
        Probe("6 slide joints", "error", "plant.model", args=["--set", "plant.model='slide.xml'"],
              setup=_write("slide.xml", SLIDE_MJCF)),
        Probe("binary MJCF", "error", "plant.model", args=["--set", "plant.model='bin.xml'"],
              setup=_write("bin.xml", bytes(range(256)))),
    ]
    # config files
    p += [
        Probe("Latin-1 byte in a comment", "error", "UTF-8", config=b"# caf\xe9\n[sim]\nhorizon = 0.5\n"),
        Probe("binary config", "error", "c.toml", config=bytes(range(256)) * 4),
        Probe("NUL bytes", "error", "TOML", config=b"[sim]\x00\nhorizon = 1\n"),
        Probe("bad TOML", "error", "TOML", config=b"[sim\nhorizon = 1\n"),
        Probe("top-level key", "error", "horizon", config=b"horizon = 1\n"),
        Probe("section not a table", "error", "[sim]", config=b"sim = 3\n"),
        Probe("unknown section", "error", "[simulation]", config=b"[simulation]\nhorizon = 1\n"),
        Probe("huge config", "error", "larger", config=b"#" * (2 << 20)),
        Probe("config is a directory", "error", "directory", config_path="/tmp"),
        Probe("config /proc/self/mem", "error", "/proc/self/mem", config_path="/proc/self/mem"),
        Probe("config missing", "error", "not found", config_path="/nonexistent/c.toml"),
        Probe("config /dev/zero", "error", "/dev/zero", config_path="/dev/zero"),
        Probe("empty config (the paper protocol)", "accepted", config=b""),
        Probe("config /dev/null", "error", "not a regular file", config_path="/dev/null"),
        Probe("gain table for an unknown controller", "error", "gains.pid", config=b"[gains.pid]\nalpha = 1\n"),
    ]

    # --out
    def file_at(name):
        def setup(sandbox):
            (sandbox / name).write_text("mine")
        return setup

    def link_at(sandbox):
        (sandbox / "elsewhere").mkdir()
        (sandbox / "link").symlink_to(sandbox / "elsewhere")

    def foreign_dir(sandbox):
        (sandbox / "theirs").mkdir()
        (sandbox / "theirs" / "thesis.tex").write_text("years of work")

    def old_run_plus_file(sandbox):
        d = sandbox / "old"
        d.mkdir()
        (d / "result.json").write_text(json.dumps({"written_by": "alssa-tune"}))
        (d / "notes.txt").write_text("mine")

    def home(sandbox):
        os.environ["HOME"] = str(sandbox)

    for name, out, setup, needle in [
        ("--out . --force", ".", None, "never replaces"),
        ("--out .. --force", "..", None, "never replaces"),
        ("--out / --force", "/", None, "never replaces"),
        ("--out $HOME --force", "HOME", home, "never replaces"),
        ("--out an existing file --force", "SANDBOX/f.txt", file_at("f.txt"), "not a directory"),
        ("--out a symlink --force", "SANDBOX/link", link_at, "symbolic link"),
        ("--out below a regular file", "SANDBOX/f.txt/out", file_at("f.txt"), "not a directory"),
        ("--out /proc/x", "/proc/x", None, "/proc"),
        ("--out a foreign dir --force", "SANDBOX/theirs", foreign_dir, "earlier alssa-tune"),
        ("--out a foreign dir", "SANDBOX/theirs", foreign_dir, "already exists"),
        ("--out an old run with a user file --force", "SANDBOX/old", old_run_plus_file, "earlier alssa-tune"),
    ]:
        p.append(Probe(name, "error", needle, args=["--out", out, "--force"] if "--force" in name
                       else ["--out", out], setup=setup))
    return p


def _resolve_out(probe: Probe, sandbox: Path) -> Probe:
    """Fill SANDBOX / HOME placeholders of an --out probe for this sandbox."""
    args = [a.replace("SANDBOX", str(sandbox)) for a in probe.args]
    args = [str(sandbox) if a == "HOME" else a for a in args]
    return Probe(**{**probe.__dict__, "args": args})


def _key():
    import jax

    return jax.random.PRNGKey(0)


def api_probes() -> list[Probe]:
    import numpy as np

    from alssa_jax.config import GainsConfig, SearchConfig, SimConfig, TSMConfig, from_dict

    cfg = aj.Config(sim=SimConfig(horizon=0.05))
    good = {"alpha": 2.0, "beta": 0.4, "k1": 0.5, "k2": 0.5, "k3": 0.5, "k4": 0.5}
    V = ValueError
    calls = [
        ("evaluate (B, 5)", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones((3, 5))), V, "(B, 6)"),
        ("evaluate (B, 7)", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones((3, 7))), V, "(B, 6)"),
        ("evaluate gftsm 6 columns", lambda: aj.evaluate(cfg, "gftsm", np.ones((3, 6))), V, "(B, 4)"),
        ("evaluate (6,)", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones(6)), V, "(B, 6)"),
        ("evaluate (2, 3, 6)", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones((2, 3, 6))), V, "(B, 6)"),
        ("evaluate (0, 6)", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones((0, 6))), V, "B >= 1"),
        ("evaluate strings", lambda: aj.evaluate(cfg, "alssa_rbftsm", [["a"] * 6]), TypeError, "real numbers"),
        ("evaluate dict missing k4", lambda: aj.evaluate(cfg, "alssa_rbftsm",
                                                          {k: np.ones(2) for k in list(good)[:5]}), V, "missing k4"),
        ("evaluate ragged dict", lambda: aj.evaluate(cfg, "alssa_rbftsm",
                                                      {k: np.ones(2 + (k == "k4")) for k in good}), V, "(B,)"),
        ("evaluate unknown controller", lambda: aj.evaluate(cfg, "pid", np.ones((1, 6))), V, "alssa_rbftsm"),
        ("evaluate controller 3", lambda: aj.evaluate(cfg, 3, np.ones((1, 6))), TypeError, "controller"),
        ("evaluate config 3", lambda: aj.evaluate(3, "alssa_rbftsm", np.ones((1, 6))), TypeError, "config"),
        ("evaluate bad scenarios", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones((2, 6)),
                                                        scenarios=aj.Scenario(np.zeros(6), np.zeros(6), 0.0, 1.0)),
         V, "scenarios.initial_position"),
        ("evaluate scenarios not a Scenario", lambda: aj.evaluate(cfg, "alssa_rbftsm", np.ones((2, 6)),
                                                                   scenarios={"a": 1}), TypeError, "Scenario"),
        ("simulate misspelled gain", lambda: aj.simulate(cfg, "alssa_rbftsm", {
            **{k: v for k, v in good.items() if k != "k4"}, "k5": 1.0}), V, "did you mean 'k4'"),
        ("simulate extra gain", lambda: aj.simulate(cfg, "alssa_rbftsm", {**good, "k9": 1.0}), V, "unknown 'k9'"),
        ("simulate missing gain", lambda: aj.simulate(cfg, "alssa_rbftsm", {"alpha": 1.0}), V, "missing beta"),
        ("simulate gftsm given tsm gains", lambda: aj.simulate(cfg, "gftsm", good), V, "phi"),
        ("simulate unknown controller", lambda: aj.simulate(cfg, "pid"), V, "alssa_rbftsm, rbf_fntsm, gftsm"),
        ("simulate vector (5,)", lambda: aj.simulate(cfg, "alssa_rbftsm", np.ones(5)), V, "(6,)"),
        ("simulate gain array", lambda: aj.simulate(cfg, "alssa_rbftsm", {**good, "alpha": [1, 2]}), V, "'alpha'"),
        ("simulate string gain", lambda: aj.simulate(cfg, "alssa_rbftsm", {**good, "alpha": "x"}), TypeError, "'alpha'"),
        ("simulate NaN gain", lambda: aj.simulate(cfg, "alssa_rbftsm", {**good, "k4": float("nan")}),
         V, "'k4' must be finite"),
        ("evaluate inf gain", lambda: aj.evaluate(cfg, "alssa_rbftsm", [[1, 2, 3, 4, 5, float("inf")]]),
         V, "must be finite"),
        ("get_engine(3)", lambda: aj.get_engine(3), TypeError, "Config or the path"),
        ("get_engine(missing file)", lambda: aj.get_engine("nope.toml"), ConfigError, "not found"),
        ("Engine(3)", lambda: aj.Engine(3), TypeError, "Config"),
        ("engine.evaluate unknown controller", lambda: aj.get_engine(cfg).evaluate("pid", np.ones((1, 6))),
         V, "allowed: alssa_rbftsm"),
        ("engine.trajectory unknown controller", lambda: aj.get_engine(cfg).trajectory("pid"), V, "allowed"),
        ("engine.evaluate scenarios 3", lambda: aj.get_engine(cfg).evaluate("alssa_rbftsm", np.ones((2, 6)),
                                                                          scenarios=3), TypeError, "Scenario"),
        ("engine.evaluate (0, 6)", lambda: aj.get_engine(cfg).evaluate("alssa_rbftsm", np.ones((0, 6))),
         V, "B >= 1"),
        ("engine.evaluate strings", lambda: aj.get_engine(cfg).evaluate("alssa_rbftsm", "abc"), TypeError,
         "real numbers"),
        ("engine.trajectory scenario 3", lambda: aj.get_engine(cfg).trajectory("alssa_rbftsm", None, 3),
         TypeError, "Scenario"),
        ("engine.trajectory missing gains", lambda: aj.get_engine(cfg).trajectory("alssa_rbftsm", {"alpha": 1.0}),
         V, "missing beta"),
        ("run_search(Config)", lambda: aj.run_search(cfg), TypeError, "get_engine"),
        ("run_search unknown optimizer", lambda: aj.run_search(aj.get_engine(cfg), optimizer="nope"),
         V, "allowed: alssa"),
        ("run_search optimizer 3", lambda: aj.run_search(aj.get_engine(cfg), optimizer=3), V, "allowed"),
        ("run_search runs 0", lambda: aj.run_search(aj.get_engine(cfg), runs=0), V, "runs must be in"),
        ("run_search de with 2 candidates", lambda: aj.run_search(aj.get_engine(
            aj.Config(sim=SimConfig(horizon=0.05), search=SearchConfig(population=2))), optimizer="de"),
         V, "de needs search.population >= 4"),
        ("run_search seed -1", lambda: aj.run_search(aj.get_engine(cfg), seed=-1), V, "seed must be in"),
        ("run_search seed 1.5", lambda: aj.run_search(aj.get_engine(cfg), seed=1.5), TypeError, "integer"),
        ("run_search seed at the top", lambda: aj.run_search(aj.get_engine(cfg), seed=2**31 - 1, runs=2),
         V, "seed + runs - 1"),
        ("minimize strategy 'alssa'", lambda: aj.minimize(lambda x: x.sum(-1), "alssa", _key(), np.zeros(2),
                                                          np.ones(2)), TypeError, "get_strategy"),
        ("minimize key 0", lambda: aj.minimize(lambda x: x.sum(-1), aj.ALSSA, 0, np.zeros(2), np.ones(2)),
         TypeError, "PRNGKey"),
        ("minimize lower > upper", lambda: aj.minimize(lambda x: x.sum(-1), aj.ALSSA, _key(), np.ones(2),
                                                       np.zeros(2)), V, "lower < upper"),
        ("minimize infinite bound", lambda: aj.minimize(lambda x: x.sum(-1), aj.ALSSA, _key(), np.zeros(2),
                                                        np.full(2, np.inf)), V, "finite"),
        ("make_minimize strategy None", lambda: aj.make_minimize(lambda x: x.sum(-1), None), TypeError,
         "Strategy"),
        ("load_config(None)", lambda: aj.load_config(None), TypeError, "path"),
        ("load_config(3)", lambda: aj.load_config(3), TypeError, "path"),
        ("load_config overrides='a=b'", lambda: aj.load_config(SMOKE, "a=b"), TypeError, "overrides"),
        ("load_config overrides=[3]", lambda: aj.load_config(SMOKE, [3]), TypeError, "override"),
        ("load_config a directory", lambda: aj.load_config("/tmp"), ConfigError, "directory"),
        ("SimConfig(horizon=-1)", lambda: SimConfig(horizon=-1), ConfigError, "sim.horizon"),
        ("SimConfig(horizon='x')", lambda: SimConfig(horizon="x"), ConfigError, "sim.horizon"),
        ("SimConfig(backend='cuda')", lambda: SimConfig(backend="cuda"), ConfigError, "sim.backend"),
        ("SearchConfig(population=0)", lambda: SearchConfig(population=0), ConfigError, "search.population"),
        ("SearchConfig(controller='gftsm', lower=6 values)",
         lambda: SearchConfig(controller="gftsm", lower=(0.1,) * 6), ConfigError, "search.lower"),
        ("TSMConfig(gamma=-1)", lambda: TSMConfig(gamma=-1.0), ConfigError, "tsm.gamma"),
        ("GainsConfig partial", lambda: GainsConfig(alssa_rbftsm={"alpha": 1.0}), ConfigError, "missing"),
        ("Config(sim=3)", lambda: aj.Config(sim=3), ConfigError, "[sim]"),
        ("from_dict([])", lambda: from_dict([]), ConfigError, "top level"),
    ]
    return [Probe(name, "raises", needle, call=fn, exc=exc) for name, fn, exc, needle in calls]


# -- real runs: signals and runs where every candidate diverges --------------------------------

def _cli_process(out: Path, *extra: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "alssa_jax.cli", "--config", str(SMOKE),
                             "--out", str(out), *extra], env=env, cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def signal_probe(name: str, sig: int, when: str, twice: bool = False, nested: bool = False) -> str | None:
    """Start alssa-tune, send sig when `when` ("start": 1 s after main() began, i.e. while it
    compiles; "search": once the progress bar moves), check the exit code, the message and that
    nothing is left behind. (A signal during `import alssa_jax`, before main() runs, is Python's.)"""
    with tempfile.TemporaryDirectory(prefix="alssa-corpus-") as d:
        base = Path(d)
        (base / SENTINEL).write_text("keep")
        out = base / "a" / "b" / "out" if nested else base / "out"
        extra = ["--set", "search.iterations=100000", "--set", "sim.horizon=0.05",
                 "--set", "search.progress_every=1"]
        proc = _cli_process(out, *extra, cwd=base)
        try:
            if when == "start":   # once main() runs (the partial folder exists): compiling
                deadline = time.time() + 240
                parent = out.parent
                while time.time() < deadline and proc.poll() is None and not (
                        parent.exists() and any(p.name.startswith(".out.partial") for p in parent.iterdir())):
                    time.sleep(0.05)
                time.sleep(1.0)
            else:        # wait for the first progress update on stderr
                buf = ""
                deadline = time.time() + 240
                while time.time() < deadline and "it/s" not in buf:
                    ch = proc.stderr.read(1)
                    if not ch:
                        break
                    buf += ch
            t0 = time.time()
            proc.send_signal(sig)
            if twice:
                time.sleep(0.2)
                proc.send_signal(sig)
            _, err = proc.communicate(timeout=120)
            took = time.time() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
        want = 128 + sig
        left = sorted(str(p.relative_to(base)) for p in base.rglob("*") if p.name != SENTINEL)
        if "Traceback" in err or "pure virtual" in err:
            return f"{name}: traceback / abort: {err.strip().splitlines()[-1]}"
        if proc.returncode != want:
            return f"{name}: exit {proc.returncode}, expected {want}"
        if left:
            return f"{name}: left behind {left}"
        if took > 10:
            return f"{name}: took {took:.1f} s to stop"
    return None


def diverging_run_probe(name: str, setting: str) -> str | None:
    """Every candidate diverges: exit 3, one line saying so, nothing written."""
    with tempfile.TemporaryDirectory(prefix="alssa-corpus-") as d:
        out = Path(d) / "out"
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet", "--set", setting,
                               "--set", "sim.horizon=0.05", "--set", "search.iterations=2"])
            except BaseException:
                return f"{name}: traceback: {traceback.format_exc().strip().splitlines()[-1]}"
        lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("alssa-tune: error:")]
        if rc != cli.EXIT_NO_FINITE or len(lines) != 1 or "no candidate" not in lines[0]:
            return f"{name}: exit {rc}, {err.getvalue().strip()[-200:]!r}"
        if out.exists() or any(Path(d).iterdir()):
            return f"{name}: wrote {list(Path(d).iterdir())}"
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    verbose = "-v" in argv
    home = os.environ.get("HOME")
    failures, count = [], 0
    t0 = time.time()
    for probe in cli_probes():
        with tempfile.TemporaryDirectory(prefix="alssa-corpus-") as d:
            why = run_cli_probe(_resolve_out(probe, Path(d)), Path(d))
        if home is not None:
            os.environ["HOME"] = home
        count += 1
        if why:
            failures.append(f"cli  {probe.name}: {why}")
        elif verbose:
            print(f"ok   cli  {probe.name}")
    for probe in api_probes():
        why = run_api_probe(probe)
        count += 1
        if why:
            failures.append(f"api  {probe.name}: {why}")
        elif verbose:
            print(f"ok   api  {probe.name}")
    if "--runs" in argv:
        for name, setting in [("divergence_threshold 1e-9", "sim.divergence_threshold=1e-9"),
                              ("armature 0", "plant.armature=0")]:
            count += 1
            why = diverging_run_probe(name, setting)
            if why:
                failures.append(f"run  {why}")
            elif verbose:
                print(f"ok   run  {name}")
    if "--signals" in argv:
        for args in [("SIGINT during compilation", signal.SIGINT, "start"),
                     ("SIGTERM during compilation", signal.SIGTERM, "start"),
                     ("SIGINT during the search", signal.SIGINT, "search"),
                     ("SIGTERM during the search", signal.SIGTERM, "search"),
                     ("double SIGINT", signal.SIGINT, "search", True),
                     ("SIGINT with --out a/b/out", signal.SIGINT, "search", False, True)]:
            count += 1
            why = signal_probe(*args)
            if why:
                failures.append(f"sig  {why}")
            elif verbose:
                print(f"ok   sig  {args[0]}")
    for f in failures:
        print("FAIL " + f)
    print(f"corpus: {count} probes, {len(failures)} failed ({time.time() - t0:.1f} s)")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
