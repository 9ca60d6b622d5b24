"""Config loading: defaults are SPEC's, bad configs raise one line naming the key."""

from pathlib import Path

import pytest

import alssa_jax as aj
from alssa_jax.config import Config, ConfigError, from_dict, load_config, to_toml

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["paper", "smoke", "alssa-vs-ssa", "wide-bounds"])
def test_shipped_configs_load(name):
    cfg = load_config(ROOT / "configs" / f"{name}.toml")
    assert Path(cfg.plant.model).is_file()


def test_paper_config_is_the_paper():
    cfg = load_config(ROOT / "configs" / "paper.toml")
    assert (cfg.search.population, cfg.search.iterations) == (30, 500)
    assert (cfg.sim.horizon, cfg.sim.dt) == (10.0, 0.001)
    assert cfg.plant.model_scale == 0.8 and cfg.plant.disturbance_amplitude == 0.5
    assert cfg.tsm.gamma == 0.01 and cfg.tsm.eps_n == 0.1 and len(cfg.tsm.rbf_centres) == 13
    assert cfg.gains.paper_tuned == dict(alpha=2.7, beta=1.8, k1=0.1, k2=0.8, k3=1.4, k4=1.5)
    assert to_toml(cfg) == to_toml(Config(source=cfg.source))   # every value is SPEC's default


def test_resolved_toml_round_trips(tmp_path):
    cfg = from_dict({"sim": {"horizon": 2.0}, "search": {"population": 7}})
    path = tmp_path / "resolved.toml"
    path.write_text(to_toml(cfg))
    again = load_config(path)
    assert to_toml(again).splitlines()[1:] == to_toml(cfg).splitlines()[1:]


@pytest.mark.parametrize("data, key", [
    ({"sim": {"horizn": 1.0}}, "sim.horizn"),
    ({"simulation": {}}, "[simulation]"),
    ({"sim": {"horizon": "long"}}, "sim.horizon"),
    ({"sim": {"horizon": 0.0}}, "sim.horizon"),
    ({"sim": {"dt": -0.001}}, "sim.dt"),
    ({"search": {"population": 0}}, "search.population"),
    ({"search": {"population": 2.5}}, "search.population"),
    ({"search": {"iterations": 0}}, "search.iterations"),
    ({"search": {"lower": [1, 1, 1, 1, 1, 1], "upper": [3, 3, 3, 3, 1, 3]}}, "search.lower[4]"),
    ({"search": {"lower": [0.1, 0.1]}}, "search.lower"),
    ({"search": {"optimizer": "bfgs"}}, "search.optimizer"),
    ({"search": {"controller": "pid"}}, "search.controller"),
    ({"plant": {"model": "nowhere.xml"}}, "plant.model"),
    ({"plant": {"armature": [0.1, 0.1]}}, "plant.armature"),
    ({"gains": {"alssa_rbftsm": {"k9": 1.0}}}, "gains.alssa_rbftsm.k9"),
    ({"sim": {"integrator": "rk45"}}, "sim.integrator"),
    ({"sim": {"disable_constraints": 1}}, "sim.disable_constraints"),
])
def test_bad_config_names_the_key(data, key):
    with pytest.raises(ConfigError) as exc:
        from_dict(data)
    msg = str(exc.value)
    assert key in msg and "\n" not in msg


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nhorizon = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)


def test_overrides_and_scalar_broadcast(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[plant]\narmature = 0.05\n")
    cfg = load_config(path, ["sim.horizon=1.5", "search.optimizer=ssa", "search.upper=[4,4,4,4,4,4]"])
    assert cfg.plant.armature == (0.05,) * 6
    assert cfg.sim.horizon == 1.5 and cfg.search.optimizer == "ssa" and cfg.search.upper == (4.0,) * 6
    with pytest.raises(ConfigError, match="search.populaton"):
        load_config(path, ["search.populaton=3"])


def test_relative_model_path_is_relative_to_the_config(tmp_path):
    (tmp_path / "m").mkdir()
    src = Path(Config().plant.model)
    (tmp_path / "m" / "arm.xml").write_text(src.read_text())
    path = tmp_path / "c.toml"
    path.write_text('[plant]\nmodel = "m/arm.xml"\n')
    assert load_config(path).plant.model == str((tmp_path / "m" / "arm.xml").resolve())


def test_gftsm_search_gets_four_bounds():
    cfg = from_dict({"search": {"controller": "gftsm"}})
    assert cfg.search.lower == (0.1,) * 4 and cfg.search.upper == (3.0,) * 4
    with pytest.raises(aj.ConfigError, match=r"search.lower: expected 4 values for gftsm"):
        from_dict({"search": {"controller": "gftsm", "lower": [0.1] * 6}})


def test_committed_records_hold_no_absolute_paths():
    results = ROOT / "benchmarks" / "results"
    for path in results.rglob("config.toml"):
        text = path.read_text()
        assert 'model = "/' not in text and "(from /" not in text, path
        assert Path(load_config(path).plant.model) == (ROOT / "assets" / "irb120.xml").resolve(), path
    for path in results.rglob("*.json"):
        assert '": "/' not in path.read_text(), path
    for path in [*results.rglob("*.json"), *results.rglob("*.log"), *results.rglob("*.md")]:
        text = path.read_text(errors="replace")
        assert not any(p in text for p in ("/work/", "/tmp/", "/root/", "/home/")), path


def test_a_config_written_with_a_byte_order_mark_or_crlf_loads(tmp_path):
    """Windows editors write a UTF-8 byte-order mark and CRLF line ends: the same config."""
    from alssa_jax.config import load_config

    body = "[sim]\nhorizon = 0.05\n[search]\npopulation = 4\n"
    (tmp_path / "bom.toml").write_bytes(b"\xef\xbb\xbf" + body.encode())
    (tmp_path / "crlf.toml").write_bytes(body.replace("\n", "\r\n").encode())
    for name in ("bom.toml", "crlf.toml"):
        cfg = load_config(tmp_path / name)
        assert cfg.sim.horizon == 0.05 and cfg.search.population == 4, name
