"""alssa-tune never loses a user's files: what --force may replace, and the final rename.

The run itself is replaced by a stub (`cli._run`) where only the output handling is under test.
"""

import json
import os
import time
from pathlib import Path

import pytest

from alssa_jax import cli

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "smoke.toml"


def _stub_run(cfg, out, quiet, stop=None, **options):
    """What a run writes, in a few ms."""
    (out / "config.toml").write_text("# stub\n")
    (out / "result.json").write_text(json.dumps({"written_by": getattr(cli, "SIGNATURE", "alssa-tune")}))
    return "summary"


def _user_files(folder: Path) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "thesis.tex").write_text("years of work")
    (folder / "sub").mkdir(exist_ok=True)
    (folder / "sub" / "data.csv").write_text("1,2,3")
    return {p.relative_to(folder): p.read_bytes() if p.is_file() else None for p in folder.rglob("*")}


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() if p.is_file() else None for p in folder.rglob("*")}


@pytest.fixture
def stubbed(monkeypatch, tmp_path):
    """The stub run, and a guard so that even broken code can delete nothing outside tmp_path."""
    monkeypatch.setattr(cli, "_run", _stub_run)
    real_rmtree = cli.shutil.rmtree

    def guarded_rmtree(path, *args, **kw):
        if Path(tmp_path) not in Path(path).resolve().parents:
            raise AssertionError(f"rmtree outside the test folder: {path}")
        return real_rmtree(path, *args, **kw)

    monkeypatch.setattr(cli.shutil, "rmtree", guarded_rmtree)


@pytest.mark.parametrize("where", [".", "..", "cwd-abs", "config-dir", "config-parent"])
def test_force_never_touches_cwd_or_parents_of_cwd_or_config(tmp_path, monkeypatch, capsys, stubbed, where):
    work = tmp_path / "proj" / "work"
    work.mkdir(parents=True)
    cfg = work / "c.toml"
    cfg.write_text(SMOKE.read_text())
    before = _user_files(tmp_path / "proj")
    monkeypatch.chdir(work)
    out = {".": ".", "..": "..", "cwd-abs": str(work), "config-dir": str(work),
           "config-parent": str(tmp_path / "proj")}[where]
    assert cli.main(["--config", str(cfg), "--out", out, "--force", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "never replaces" in err[0]
    after = _snapshot(tmp_path / "proj")
    assert after == before


def test_force_refuses_home_and_root(tmp_path, monkeypatch, capsys, stubbed):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    before = _user_files(tmp_path / "home")
    monkeypatch.chdir(ROOT)
    for out in (str(tmp_path / "home"), "/"):
        assert cli.main(["--config", str(SMOKE), "--out", out, "--force", "--quiet"]) == 2
        assert "never replaces" in capsys.readouterr().err
    assert _snapshot(tmp_path / "home") == before


def test_force_refuses_a_dir_alssa_tune_did_not_write(tmp_path, capsys, stubbed):
    out = tmp_path / "out"
    before = _user_files(out)
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--force", "--quiet"]) == 2
    assert "replaces only a directory an earlier alssa-tune wrote" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_force_refuses_an_earlier_run_holding_a_foreign_file(tmp_path, capsys, stubbed):
    out = tmp_path / "out"
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 0
    (out / "notes.txt").write_text("mine")
    before = _snapshot(out)
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--force", "--quiet"]) == 2
    assert _snapshot(out) == before


def test_force_replaces_an_earlier_run(tmp_path, capsys, stubbed):
    out = tmp_path / "out"
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 0
    (out / "config.toml").write_text("old")
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--force", "--quiet"]) == 0
    assert (out / "config.toml").read_text() == "# stub\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]     # no partial or old folder left


@pytest.mark.parametrize("kind", ["file", "symlink", "below-a-file", "proc"])
def test_bad_out_is_refused_before_any_work(tmp_path, capsys, monkeypatch, kind):
    def never(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(cli, "_run", never)
    target = tmp_path / "target"
    target.write_text("precious")
    out = {"file": target, "symlink": tmp_path / "link", "below-a-file": target / "out",
           "proc": Path("/proc/x")}[kind]
    if kind == "symlink":
        (tmp_path / "elsewhere").mkdir()
        out.symlink_to(tmp_path / "elsewhere")
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--force", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"alssa-tune: error: --out {out}")
    assert target.read_text() == "precious"


def test_a_dir_that_appears_during_the_run_is_never_replaced(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"

    def racing(cfg, tmp, quiet, stop=None, **options):
        _user_files(out)            # someone else makes DIR while the run goes on
        return _stub_run(cfg, tmp, quiet)

    monkeypatch.setattr(cli, "_run", racing)
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 2
    assert "appeared during the run" in capsys.readouterr().err
    assert (out / "thesis.tex").read_text() == "years of work"
    kept = [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial")]
    assert len(kept) == 1 and (kept[0] / "result.json").is_file()   # the run's files are kept too


def test_an_empty_dir_that_appears_during_the_run_is_not_replaced(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"

    def racing(cfg, tmp, quiet, stop=None, **options):
        out.mkdir()                 # rename(2) would silently replace an empty directory
        (tmp_path / "marker").write_text(str(os.stat(out).st_ino))
        return _stub_run(cfg, tmp, quiet)

    monkeypatch.setattr(cli, "_run", racing)
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 2
    assert str(os.stat(out).st_ino) == (tmp_path / "marker").read_text() and not any(out.iterdir())


def test_failed_run_removes_the_parents_it_created(tmp_path, monkeypatch):
    def broken(cfg, tmp, quiet, stop=None, **options):
        raise RuntimeError("boom")

    monkeypatch.setattr(cli, "_run", broken)
    with pytest.raises(RuntimeError):
        cli.main(["--config", str(SMOKE), "--out", str(tmp_path / "a" / "b" / "out"), "--quiet"])
    assert list(tmp_path.iterdir()) == []


def test_an_empty_dir_given_as_out_is_filled(tmp_path, capsys, stubbed):
    out = tmp_path / "out"
    out.mkdir()                     # mkdir out; alssa-tune --out out
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 0
    assert (out / "result.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]     # no partial folder left


@pytest.mark.parametrize("change", ["file-inside", "replaced"])
def test_an_empty_out_that_changes_during_the_run_is_left_alone(tmp_path, capsys, monkeypatch, change):
    out = tmp_path / "out"
    out.mkdir()

    def racing(cfg, tmp, quiet, stop=None, **options):
        if change == "file-inside":
            (out / "thesis.tex").write_text("years of work")
        else:                       # another empty directory of the same name
            out.rmdir()
            time.sleep(0.02)        # file times tick coarsely (a jiffy): a later directory
            out.mkdir()
            (tmp_path / "marker").write_text(str(os.stat(out).st_ino))
        return _stub_run(cfg, tmp, quiet)

    monkeypatch.setattr(cli, "_run", racing)
    assert cli.main(["--config", str(SMOKE), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "changed during the run" in err[0] and "left alone" in err[0]
    if change == "file-inside":
        assert [p.name for p in out.iterdir()] == ["thesis.tex"]
        assert (out / "thesis.tex").read_text() == "years of work"
    else:
        assert str(os.stat(out).st_ino) == (tmp_path / "marker").read_text() and not any(out.iterdir())
    kept = [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial")]
    assert len(kept) == 1 and (kept[0] / "result.json").is_file()   # the run's files are kept


def test_finish_out_never_replaces_a_filled_empty_dir_even_after_the_identity_check(tmp_path, monkeypatch):
    """The identity check and rename(2) are not one step: rename itself refuses a non-empty DIR."""
    out, tmp = tmp_path / "out", tmp_path / "tmp"
    out.mkdir()
    tmp.mkdir()
    (tmp / "result.json").write_text("{}")
    empty = cli._empty_dir_id(out)
    real = cli._empty_dir_id

    def late_writer(path):
        ident = real(path)
        (out / "thesis.tex").write_text("years of work")     # lands between check and rename
        return ident

    monkeypatch.setattr(cli, "_empty_dir_id", late_writer)
    with pytest.raises(cli.OutError, match="changed during the run"):
        cli.finish_out(tmp, out, False, empty)
    assert (out / "thesis.tex").read_text() == "years of work" and (tmp / "result.json").is_file()
