"""The report's figures: the five joint figures share one grid, and each is what it would be
drawn alone (nothing of one figure leaks into the next)."""

import threading
from pathlib import Path

import numpy as np

from alssa_jax import report
from alssa_jax.types import Trajectory


def _trajectories() -> dict:
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 0.5, 200)
    q_ref = 0.1 * np.sin(t)[:, None] * np.ones(6)
    qvel_ref = 0.1 * np.cos(t)[:, None] * np.ones(6)
    out = {}
    for k, name in enumerate(("gftsm", "rbf_fntsm", "alssa_rbftsm")):
        q = q_ref + 0.01 * (k + 1) * rng.standard_normal((200, 6))
        qvel = qvel_ref + 0.1 * rng.standard_normal((200, 6))
        tau = (k + 1) * 10.0 * rng.standard_normal((200, 6))       # another scale than q
        if name == "gftsm":                                          # diverged: NaN after it
            q[150:], qvel[150:], tau[150:] = np.nan, np.nan, np.nan
        out[name] = Trajectory(t, q, qvel, q_ref, qvel_ref, tau, q - q_ref, np.zeros((200, 6)))
    return out


def test_each_shared_grid_figure_equals_the_figure_drawn_alone(tmp_path, monkeypatch):
    trajs = _trajectories()
    figures = dict(report.FIGURES)
    (tmp_path / "all").mkdir()
    assert report.write_figures(trajs, None, tmp_path / "all") == list(figures)
    for fname in figures:
        (tmp_path / fname).mkdir()
        monkeypatch.setattr(report, "FIGURES", {fname: figures[fname]})
        assert report.write_figures(trajs, None, tmp_path / fname) == [fname]
        assert (tmp_path / "all" / fname).read_bytes() == (tmp_path / fname / fname).read_bytes(), fname


def test_each_figure_is_scaled_to_its_own_data(tmp_path, monkeypatch):
    """Every panel's y-limits fit the series it shows (5 % margins), not an earlier figure's;
    the reference is drawn in the q and qdot figures only."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    trajs = _trajectories()
    seen = {}
    name_of = {title: fname for fname, (title, _, _) in report.FIGURES.items()}
    draw = FigureCanvasAgg.draw

    def record(canvas):                       # each joint figure is drawn once, then encoded
        fig = canvas.figure
        seen[name_of[fig._suptitle.get_text()]] = [
            (ax.get_ylim(), [ln.get_ydata() for ln in ax.get_lines()]) for ax in fig.axes]
        return draw(canvas)

    monkeypatch.setattr(FigureCanvasAgg, "draw", record)
    report.write_figures(trajs, None, tmp_path)
    for fname, (_, key, _) in report.FIGURES.items():
        for j, (ylim, shown) in enumerate(seen[fname]):
            series = [report._series(tr, key)[:, j] for tr in trajs.values()]
            if key in ("q", "qvel"):
                ref = trajs["gftsm"].q_ref if key == "q" else trajs["gftsm"].qvel_ref
                series.append(ref[:, j])
            drawn = [np.asarray(y, float) for y in shown if len(y)]
            assert len(drawn) == len(series), (fname, j)        # the reference only where it belongs
            lo, hi = np.nanmin(np.concatenate(series)), np.nanmax(np.concatenate(series))
            span = hi - lo
            assert ylim[0] <= lo and ylim[1] >= hi, (fname, j, ylim, lo, hi)
            assert ylim[1] - ylim[0] <= 1.2 * span, (fname, j, ylim, lo, hi)


def test_no_figure_is_started_once_stop_is_set(tmp_path):
    stop = threading.Event()
    stop.set()
    assert report.write_figures(_trajectories(), np.ones((3, 1)), tmp_path, stop=stop) == []
    assert list(tmp_path.iterdir()) == []


def test_the_pngs_encoded_in_a_thread_are_savefigs_bytes(tmp_path, monkeypatch):
    """Each joint figure is drawn, then PNG-encoded in a thread while the next is drawn: the
    file has the bytes fig.savefig(path, dpi=report.DPI) writes from the same figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    name_of = {title: fname for fname, (title, _, _) in report.FIGURES.items()}
    (tmp_path / "savefig").mkdir()
    draw, inside = FigureCanvasAgg.draw, []

    def savefig_then_draw(canvas):            # savefig first: the pixels read after are draw's
        if not inside:                        # savefig draws too
            inside.append(1)
            fig = canvas.figure
            fig.savefig(tmp_path / "savefig" / name_of[fig._suptitle.get_text()], dpi=report.DPI)
            inside.clear()
        draw(canvas)

    monkeypatch.setattr(FigureCanvasAgg, "draw", savefig_then_draw)
    written = report.write_figures(_trajectories(), None, tmp_path)
    assert written == list(report.FIGURES)
    for fname in written:
        assert (tmp_path / fname).read_bytes() == (tmp_path / "savefig" / fname).read_bytes(), fname


def test_an_encoding_error_is_raised_once_every_png_is_done(tmp_path, monkeypatch):
    calls = []

    def encode(rgba, path):
        calls.append(path.name)
        if len(calls) == 2:
            raise OSError(28, "No space left on device")
        return real(rgba, path)

    real = report._encode_png
    monkeypatch.setattr(report, "_encode_png", encode)
    try:
        report.write_figures(_trajectories(), None, tmp_path)
    except OSError as exc:
        assert exc.errno == 28
    else:
        raise AssertionError("the encoding error was lost")
    assert len(calls) == len(report.FIGURES)   # the others were written, whole, before it rose
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(set(report.FIGURES) - {calls[1]})
