"""Bad inputs get one clear line, never a traceback (issue 10): a subset of tests/corpus.py, the
Python API's argument checks, the config checked on construction, and the meaningless-but-valid
cases decided one way or the other."""

import dataclasses
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import alssa_jax as aj
import corpus
from alssa_jax import cli
from alssa_jax.config import Config, ConfigError, GainsConfig, SearchConfig, SimConfig, load_config

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "smoke.toml"

CLI_SUBSET = [
    "--set search.population=99999999999999999999", "--seed 2**63", "seed 2**63-1 with runs 2",
    "--set sim.unroll=1000000", "--set sim.horizon=1e9", "--set sim.dt=1e-12",
    "--set search.runs=1000000000", "--set search.iterations=1000000000",
    "population x iterations too large",
    "--set sim.horizon=0.002", "--set search.w_min=0.95", "--set tsm.gamma=-1",
    "--set search.lower=[0, 0.1, 0.1, 0.1, 0.1, 0.1]", "--set search.lower=[0.1, 0.1, -1, 0.1, 0.1, 0.1]",
    "--set gains.alssa_rbftsm.alpha=-1",
    "--set plant.model='/etc/passwd'", "2-joint MJCF", "6 slide joints", "search.devices 4 on 1 device",
    "Latin-1 byte in a comment", "binary config", "config is a directory", "config /proc/self/mem",
    "--seed abc", "--set sim.horizon.x=1",
    "--out . --force", "--out an existing file --force", "--out a symlink --force",
    "--out below a regular file", "--out /proc/x",
    "empty config (the paper protocol)",
]
_CLI = {p.name: p for p in corpus.cli_probes()}
_API = {p.name: p for p in corpus.api_probes()}


def test_the_corpus_holds_at_least_150_probes():
    assert len(_CLI) + len(_API) >= 150


@pytest.mark.parametrize("name", CLI_SUBSET)
def test_cli_probe(name, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", os.environ.get("HOME", "/root"))
    why = corpus.run_cli_probe(corpus._resolve_out(_CLI[name], tmp_path), tmp_path)
    assert why is None, why


@pytest.mark.parametrize("name", sorted(_API))
def test_api_probe(name):
    why = corpus.run_api_probe(_API[name])
    assert why is None, why


def test_unreadable_config_is_one_line(tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root reads every file")
    path = tmp_path / "c.toml"
    path.write_text("[sim]\n")
    path.chmod(0)
    with pytest.raises(ConfigError, match="cannot be read"):
        load_config(path)


# -- the config: validated on construction, hashable, keyed on content ----------------------

def test_config_built_in_code_is_validated():
    with pytest.raises(ConfigError, match="sim.horizon"):
        SimConfig(horizon=-1)
    with pytest.raises(ConfigError, match="search.population"):
        dataclasses.replace(SearchConfig(), population=0)
    assert SimConfig(horizon=1).horizon == 1.0 and isinstance(SimConfig(horizon=1).horizon, float)
    assert SearchConfig(lower=[0.2] * 6).lower == (0.2,) * 6      # lists become tuples
    assert SearchConfig(controller="gftsm").lower == (0.1,) * 4     # default bounds follow the gains


def test_config_is_hashable_and_its_key_ignores_the_source(tmp_path):
    copy = tmp_path / "elsewhere.toml"
    copy.write_text(SMOKE.read_text())
    a, b = load_config(SMOKE), load_config(copy)
    assert a.source != b.source
    assert a == b and hash(a) == hash(b) and a.key() == b.key()
    assert {a: 1}[b] == 1
    assert a != dataclasses.replace(a, sim=SimConfig(horizon=0.4))


def test_gains_keep_attribute_and_item_access():
    g = Config().gains
    assert g.alssa_rbftsm["alpha"] == 2.0 and g.gftsm.phi == 0.5
    assert list(g.paper_tuned) == ["alpha", "beta", "k1", "k2", "k3", "k4"]
    assert g.paper_tuned == dict(alpha=2.7, beta=1.8, k1=0.1, k2=0.8, k3=1.4, k4=1.5)
    assert dict(GainsConfig(gftsm={"alpha": 1, "beta": 1, "phi": 1, "gamma": 1}).gftsm)["phi"] == 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.gftsm.phi = 3.0


def test_to_toml_writes_paths_relative_to_where_it_is_written(tmp_path):
    cfg = load_config(SMOKE)
    text = __import__("alssa_jax.config", fromlist=["to_toml"]).to_toml(cfg, relative_to=tmp_path)
    assert 'model = "/' not in text and "(from /" not in text      # no absolute path
    (tmp_path / "config.toml").write_text(text)
    again = load_config(tmp_path / "config.toml")
    assert again == cfg and Path(again.plant.model) == Path(cfg.plant.model).resolve()


@pytest.mark.parametrize("setting, key", [
    ({"search": {"w_max": 0.3}}, "search.w_max"),        # the inertia weight must fall
    ({"tsm": {"gamma": -0.01}}, "tsm.gamma"),
    ({"search": {"lower": [0.0, 0.1, 0.1, 0.1, 0.1, 0.1]}}, "search.lower[0]"),   # alpha > 0
    ({"search": {"lower": [0.1, 0.1, -0.1, 0.1, 0.1, 0.1]}}, "search.lower[2]"),  # k1 >= 0
    ({"sim": {"horizon": 0.002}}, "sim.horizon"),        # fewer than 10 steps
])
def test_meaningless_settings_are_refused(setting, key):
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        aj.config.from_dict(setting)


def test_borderline_settings_that_stay_allowed():
    cfg = aj.config.from_dict({"sim": {"horizon": 0.01}, "tsm": {"gamma": 0.0},
                               "search": {"w_max": 0.4, "w_min": 0.4,
                                          "lower": [0.1, 0.1, 0.0, 0.0, 0.0, 0.0]}})
    assert cfg.sim.num_steps == 10 and cfg.tsm.gamma == 0.0


# -- runs: no finite candidate, strict JSON, the winning seed -------------------------------

def _fake_search(objectives, gains):
    """A run_search stand-in returning K runs with these best J and gains (T = 2 iterations)."""
    from alssa_jax.search import SearchResult

    def fake(engine, controller, optimizer, **kw):
        k = len(objectives)
        best = np.asarray(objectives, float)
        values = {"gain_names": engine.controllers[controller].gain_names,
                  "best_gains": np.asarray(gains, float), "best_objective": best,
                  "best_iteration": np.zeros(k, int), "history_best": np.stack([best, best]),
                  "history_food": np.stack([np.asarray(gains, float)] * 2),
                  "history_median": np.stack([best, best]), "compile_seconds": 0.0,
                  "run_seconds": 0.0, "optimizer": optimizer, "seeds": tuple(7 + i for i in range(k))}
        extra = {f: np.zeros((2, k)) for f in SearchResult._fields     # fields added elsewhere
                 if f not in values and f not in SearchResult._field_defaults}
        return SearchResult(**values, **extra)
    return fake


def test_no_finite_candidate_exits_3_and_writes_nothing(tmp_path, monkeypatch, capsys):
    import alssa_jax.search

    monkeypatch.setattr(alssa_jax.search, "run_search", _fake_search([np.inf, np.nan], [[1.0] * 6] * 2))
    rc = cli.main(["--config", str(SMOKE), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == cli.EXIT_NO_FINITE == 3
    assert len(err) == 1 and "no candidate had a finite J" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_result_json_is_strict_and_names_the_winning_seed(tmp_path, monkeypatch, capsys):
    import alssa_jax.search

    gains = [[2.0, 0.4, 0.5, 0.5, 0.5, 0.5], [2.5, 1.0, 1.0, 1.0, 1.0, 1.0]]
    monkeypatch.setattr(alssa_jax.search, "run_search", _fake_search([np.inf, 0.05], gains))
    out = tmp_path / "out"
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet",
                     "--set", "report.figures=false", "--set", "sim.horizon=0.05"]) == 0

    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    result = json.loads((out / "result.json").read_text(), parse_constant=refuse)
    assert result["best_run"] == 1 and result["seed"] == 8 == result["runs"][1]["seed"]
    assert result["runs"][0]["best_objective"] is None          # +inf is written as null
    assert isinstance(result["host_cpu"], str) and result["cpu_count"] >= 1   # the record names its CPU
    assert "(seed 8, best of seeds 7..8" in capsys.readouterr().out
    tables = (out / "tables.md").read_text()
    assert "t >= 0.025 s (the second half)" in tables
    assert 'model = "/' not in (out / "config.toml").read_text()


def test_tables_name_the_actual_steady_window():
    from alssa_jax.report import tables_markdown

    m = aj.Metrics(0.1, np.ones(6), np.ones(6), np.ones(6), np.ones(6), False)
    text = tables_markdown({"alssa_rbftsm": m}, "alssa_rbftsm", 10.0, {"alpha": 1.0},
                           steady_state_start=0.8)
    assert "t >= 8 s (the last 20% of the horizon)" in text and "second half" not in text


def _alssa_tune_process(args, tmp_path, **env):
    return subprocess.run([sys.executable, "-m", "alssa_jax.cli", *args], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, env=dict(os.environ, PYTHONPATH=str(ROOT), **env))


@pytest.mark.skipif(importlib.util.find_spec("libtpu") is not None, reason="this host has libtpu")
def test_a_jax_platform_that_cannot_start_is_one_line_and_leaves_nothing(tmp_path):
    """JAX_PLATFORMS naming a platform this host has not: one line naming it, exit 2, no
    traceback, no output folder or partial folder left (JAX raised from deep inside before)."""
    run = _alssa_tune_process(["--config", str(SMOKE), "--out", str(tmp_path / "out")], tmp_path,
                              JAX_PLATFORMS="tpu")
    assert run.returncode == 2, run.stderr[-2000:]
    assert "Traceback" not in run.stderr
    assert "alssa-tune: error: JAX_PLATFORMS = 'tpu': JAX could not start it (" in run.stderr
    assert list(tmp_path.iterdir()) == []


def test_an_accelerator_plugin_that_fails_to_start_is_one_warning_not_a_traceback(tmp_path):
    """A PJRT plugin whose start fails (jax[cuda12] on a host without a GPU or driver): JAX logs a
    traceback (the control); alssa-tune's start of the backends says it in one warning line and
    runs on the CPU."""
    plugin = tmp_path / "jax_plugins" / "alssa_test_broken"
    plugin.mkdir(parents=True)
    (plugin / "__init__.py").write_text("def initialize():\n    raise RuntimeError('no driver here')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(ROOT)]))
    env.pop("JAX_PLATFORMS", None)
    control = subprocess.run([sys.executable, "-c", "import jax; jax.devices()"], env=env, cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
    assert "Traceback" in control.stderr and "no driver here" in control.stderr
    (tmp_path / "file").write_text("mine")
    # the scan executor: the run needs JAX's default platforms (auto.host_only would start only
    # the CPU); an --out below a regular file then stops it after the backends started
    ours = subprocess.run([sys.executable, "-m", "alssa_jax.cli", "--config", str(SMOKE), "--set",
                           "sim.executor=scan", "--out", str(tmp_path / "file" / "out")], env=env,
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert ours.returncode == 2, ours.stderr[-2000:]
    assert "Traceback" not in ours.stderr
    assert ours.stderr.splitlines() == [
        "alssa-tune: warning: Jax plugin configuration error: Exception when calling "
        "jax_plugins.alssa_test_broken.initialize(): no driver here; JAX runs on cpu "
        "(JAX_PLATFORMS=cpu skips the plugin)",
        next(line for line in ours.stderr.splitlines() if line.startswith("alssa-tune: error: --out"))]
