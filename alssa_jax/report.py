"""The paper's report: Tables 3-4 beside the paper's values, Figures 2-6, the convergence curve."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .types import Metrics, Trajectory

LABELS = {"gftsm": "GFTSM", "rbf_fntsm": "RBF-FNTSM", "alssa_rbftsm": "ALSSA-RBFTSM"}

# The paper's Tables 3 and 4 (rad), per joint 1..6.
PAPER_TABLE3 = {
    "gftsm": [1.75e-3, 1.83e-3, 2.38e-3, 1.68e-3, 2.79e-3, 2.49e-3],
    "rbf_fntsm": [1.31e-4, 4.10e-4, 1.53e-4, 9.02e-4, 6.03e-4, 9.10e-4],
    "alssa_rbftsm": [4.13e-5, 6.48e-5, 2.19e-5, 1.57e-4, 1.07e-4, 1.16e-4],
}
PAPER_TABLE4 = {
    "gftsm": [3.65e-3, 4.43e-3, 4.84e-3, 3.33e-3, 4.42e-3, 5.65e-3],
    "rbf_fntsm": [8.07e-4, 1.50e-3, 9.98e-4, 2.16e-3, 2.12e-3, 2.33e-3],
    "alssa_rbftsm": [1.66e-4, 2.21e-4, 1.45e-4, 4.49e-4, 3.22e-4, 9.12e-4],
}


def label(name: str) -> str:
    base, _, tag = name.partition(":")
    return LABELS.get(base, base) + (f" ({tag})" if tag else "")


def _reduction(ours, base) -> list[str]:
    out = []
    for o, b in zip(ours, base):
        out.append("n/a" if not (np.isfinite(o) and np.isfinite(b) and b > 0) else f"{100 * (1 - o / b):.1f}%")
    return out


def steady_state_table(title: str, field: str, metrics: dict[str, Metrics], tuned: str,
                       paper: dict[str, list[float]]) -> str:
    """One of Tables 3/4: per joint, our controllers and reductions, then the paper's."""
    names = list(metrics)
    baselines = [n for n in names if n != tuned]
    ours = {n: np.asarray(getattr(metrics[n], field), dtype=float) for n in names}
    paper_cols = [n for n in ("gftsm", "rbf_fntsm", "alssa_rbftsm") if n in paper]
    head = (["Joint"] + [label(n) for n in names]
            + [f"vs {label(b)}" for b in baselines]
            + [f"paper {label(n)}" for n in paper_cols]
            + [f"paper vs {label(b)}" for b in ("gftsm", "rbf_fntsm")])
    red = {b: _reduction(ours[tuned], ours[b]) for b in baselines}
    pred = {b: _reduction(paper["alssa_rbftsm"], paper[b]) for b in ("gftsm", "rbf_fntsm")}
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for j in range(6):
        row = [f"Joint {j + 1}"] + [f"{ours[n][j]:.3g}" for n in names]
        row += [red[b][j] for b in baselines]
        row += [f"{paper[n][j]:.3g}" for n in paper_cols]
        row += [pred[b][j] for b in ("gftsm", "rbf_fntsm")]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def metrics_table(metrics: dict[str, Metrics]) -> str:
    """Every SPEC 4 metric per controller (J, and per-joint vectors shown as mean/max)."""
    head = ["controller", "J (rad)", r"steady mean \|e\| (max over joints)", r"steady max \|e\|",
            "torque TV (N m, sum over joints)", r"peak \|tau\| (N m)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n, m in metrics.items():
        lines.append(f"| {label(n)} | {float(m.objective):.4g} | {np.max(m.steady_mean_error):.3g} | "
                     f"{np.max(m.steady_max_error):.3g} | {np.sum(m.torque_variation):.4g} | "
                     f"{np.max(m.peak_torque):.3g} |")
    return "\n".join(lines)


def steady_window(horizon: float, steady_state_start: float) -> str:
    """The steady-state window in words, e.g. "t >= 5 s (the last 50% of the horizon)"."""
    if steady_state_start == 0.0:
        return "the whole horizon"
    if steady_state_start == 0.5:
        return f"t >= {0.5 * horizon:g} s (the second half)"
    return f"t >= {steady_state_start * horizon:g} s (the last {100 * (1 - steady_state_start):g}% of the horizon)"


def tables_markdown(metrics: dict[str, Metrics], tuned: str, horizon: float, gains: dict, *,
                    steady_state_start: float = 0.5) -> str:
    """tables.md: Tables 3-4 and every metric; steady_state_start is task.steady_state_start."""
    gain_s = ", ".join(f"{k} = {v:.4g}" for k, v in gains.items())
    parts = [
        "# Steady-state tracking errors", "",
        f"Horizon {horizon:g} s; steady-state window = {steady_window(horizon, steady_state_start)}. Ours: this run "
        f"({label(tuned)} with the tuned gains {gain_s}; baselines at the config's gains). "
        "Paper: Duan et al. 2023, Tables 3-4. Reductions are 1 - tuned/baseline.", "",
        steady_state_table("Table 3: position tracking average steady-state error (rad)",
                           "steady_mean_error", metrics, tuned, PAPER_TABLE3), "",
        steady_state_table("Table 4: position tracking maximum steady-state error (rad)",
                           "steady_max_error", metrics, tuned, PAPER_TABLE4), "",
        "### All metrics (SPEC 4)", "", metrics_table(metrics), "",
    ]
    return "\n".join(parts)


def optimizer_comparison(rows: list[dict]) -> str:
    """rows: {optimizer, runs, final_mean, final_std, iters_mean, iters_std, best}."""
    head = ["optimizer", "runs", "final J mean ± std", "best J", "iterations to within 1% (mean ± std)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(f"| {r['optimizer']} | {r['runs']} | {r['final_mean']:.4g} ± {r['final_std']:.2g} | "
                     f"{r['best']:.4g} | {r['iters_mean']:.1f} ± {r['iters_std']:.1f} |")
    return "\n".join(lines)


# -- figures ------------------------------------------------------------------------------------

FIGURES = {
    "torques.png": ("Control torques (Figure 2)", "tau", "torque (N m)"),
    "position.png": ("Position tracking (Figure 3)", "q", "q (rad)"),
    "position_error.png": ("Position tracking error (Figure 4)", "e", "e (rad)"),
    "velocity.png": ("Velocity tracking (Figure 5)", "qvel", "qdot (rad/s)"),
    "velocity_error.png": ("Velocity tracking error (Figure 6)", "edot", "edot (rad/s)"),
}


def _series(traj: Trajectory, key: str) -> np.ndarray:
    if key == "edot":
        return traj.qvel - traj.qvel_ref
    return getattr(traj, key)


def preload() -> None:
    """Import what the figures are drawn with (matplotlib's Figure and Agg canvas, 0.4-0.5 s):
    alssa-tune does it in its precompile thread, while the search runs."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: F401
    from matplotlib.figure import Figure  # noqa: F401


def _figure(**kw):
    """A matplotlib Figure on its own Agg canvas (no pyplot state, no backend switch)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kw)
    FigureCanvasAgg(fig)
    return fig


DPI = 110      # every figure's PNG


def _encode_png(rgba: np.ndarray, path: Path) -> None:
    """An Agg canvas's RGBA pixels as the PNG fig.savefig(path, dpi=DPI) writes (the same call)."""
    from matplotlib.image import imsave

    imsave(path, rgba, format="png", origin="upper", dpi=DPI)


def write_figures(trajs: dict[str, Trajectory], history_best: np.ndarray | None, out: Path, *,
                  stop=None) -> list[str]:
    """Figures 2-6 (6 joints each) and convergence.png into out; returns the file names.

    The five joint figures share one 3 x 2 grid whose lines, labels and limits are replaced
    before each is saved (building the axes and ticks anew cost 0.7-0.9 s of the five's 2.5 s).
    Each is drawn here and PNG-encoded in a thread while the next is drawn (PIL's zlib runs
    without the GIL): the same bytes as savefig. stop: a threading.Event; once set no further
    figure is started (the caller checks it).
    """
    from concurrent.futures import ThreadPoolExecutor

    pending = []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="alssa_jax-png") as encoder:
        written = _write_joint_figures(
            trajs, out, stop, lambda rgba, path: pending.append(encoder.submit(_encode_png, rgba, path)))
    # leaving the pool waited for every PNG, also when drawing raised
    for done in pending:                  # an encoding error (a full disk) raised here
        done.result()
    if history_best is not None and not (stop is not None and stop.is_set()):
        fig = _figure(figsize=(6.5, 4))
        ax = fig.subplots()
        hb = np.atleast_2d(history_best.T).T
        for k in range(hb.shape[1]):
            ax.plot(np.arange(1, hb.shape[0] + 1), hb[:, k], lw=1, alpha=0.8 if hb.shape[1] > 1 else 1)
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("best J (rad)")
        ax.set_title("Convergence of the gain search")
        ax.grid(alpha=0.3, which="both")
        fig.tight_layout()
        fig.savefig(out / "convergence.png", dpi=DPI)
        written.append("convergence.png")
    return written


def _write_joint_figures(trajs, out: Path, stop, save_png) -> list[str]:
    """Figures 2-6 drawn on one grid; save_png(rgba, path) writes each one's pixels."""
    written = []
    ref = next(iter(trajs.values()))
    # drawn at the PNG's dpi (savefig(dpi=) would set it while it draws; the layout below is in
    # figure fractions, so the pixels are the same)
    fig = _figure(figsize=(11, 8.5), dpi=DPI)
    axes = fig.subplots(3, 2, sharex=True)
    reference, lines = [], {}
    for j, ax in enumerate(axes.flat):
        reference.append(ax.plot([], [], "k--", lw=1.2, label="reference")[0])
        for name, tr in trajs.items():
            lines[name, j] = ax.plot(tr.t, tr.q[:, j], lw=0.9, label=label(name))[0]
        # y given: matplotlib skips its search for a title position (the same pixels)
        ax.set_title(f"({'abcdef'[j]}) Joint {j + 1}", fontsize=9, y=1.0)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    # axis labels at fixed places (axes fractions, where matplotlib put them for these figures):
    # placing them itself measured every tick label of the shared axes at each draw (a fifth of
    # the joint figures' time)
    for ax in axes.flat:
        ax.yaxis.set_label_coords(-0.12, 0.5)
        ax.xaxis.set_label_coords(0.5, -0.16)
    # fixed margins for this fixed 3 x 2 grid: tight_layout measured every label by drawing
    # the figure once more (1.1 s of the five figures' 3.0 s for a 0.5 s horizon)
    fig.subplots_adjust(left=0.075, right=0.985, bottom=0.065, top=0.92, hspace=0.28, wspace=0.22)
    suptitle = fig.suptitle("")
    for fname, (title, key, ylabel) in FIGURES.items():
        if stop is not None and stop.is_set():
            return written
        with_reference = key in ("q", "qvel")
        for j, ax in enumerate(axes.flat):
            if with_reference:
                reference[j].set_data(ref.t, ref.q_ref[:, j] if key == "q" else ref.qvel_ref[:, j])
            else:
                reference[j].set_data([], [])
            for name, tr in trajs.items():
                lines[name, j].set_ydata(_series(tr, key)[:, j])
            ax.set_ylabel(ylabel, fontsize=8)
            ax.relim()
            ax.autoscale_view()
        handles = ([reference[0]] if with_reference else []) + [lines[n, 0] for n in trajs]
        axes[0, 0].legend(handles=handles, fontsize=7)
        suptitle.set_text(title)
        fig.canvas.draw()
        rgba = np.array(fig.canvas.buffer_rgba())     # a copy: the grid is drawn again next
        save_png(rgba, out / fname)
        written.append(fname)
    return written


# -- robust tuning: the held-out grid and the Pareto front ----------------------------------------

def _fmt_scenario(point: dict) -> str:
    return ", ".join(f"{k} {v:.3g}" for k, v in point.items())


def heldout_markdown(heldout: dict) -> str:
    """The held-out tables from result.json's "heldout" record: a summary per gain set (median,
    mean and worst J; worst peak |tau|; median TV) and J / peak |tau| / TV per scenario."""
    sets = heldout["gain_sets"]
    names = list(sets)
    nominal = heldout.get("nominal", {})
    limit, cap = heldout.get("torque_limit") or [], heldout.get("max_torque") or []
    evaluation = heldout.get("evaluation")
    lines = [f"### Held-out grid ({heldout['count']} scenarios, disjoint from the tuning draw; "
             f"fields varied: {', '.join(heldout['fields']) or 'none'})", "",
             "Every gain set on the same plant and horizon"
             + (f" ({evaluation['backend']}, {evaluation['executor']}, {evaluation['precision']})"
                if evaluation else "")
             + (f", the drive saturating at plant.torque_limit = {_limits(limit)} N m" if limit
                else ", no drive saturation")
             + (f", objective.max_torque = {_limits(cap)} N m (commanded)" if cap else
                ", no commanded-torque limit") + ". Peaks are of the commanded torque.", "",
             "| gains | median J (rad) | mean J | worst J | nominal-scenario J | "
             "worst peak abs(tau) (N m) | median TV (N m) | saturated (peak > plant.torque_limit) "
             "| infeasible (peak > max_torque) |", "|---|---|---|---|---|---|---|---|---|"]
    for n in names:
        s = sets[n]
        j, peak, tv = (np.asarray(s[k], dtype=float) for k in ("J", "peak_torque", "torque_variation"))
        nom = f"{nominal[n]['J']:.4g}" if n in nominal else "-"
        lines.append(f"| {n} | {np.median(j):.4g} | {np.mean(j):.4g} | {np.max(j):.4g} | {nom} | "
                     f"{np.max(peak):.4g} | {np.median(tv):.4g} | {s.get('saturated', '-')} | "
                     f"{s.get('infeasible', 0)} |")
    lines += ["", "Per scenario: J (rad) / peak abs(tau) (N m) / torque variation (N m)", "",
              "| # | scenario | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    points = heldout["scenarios"]
    for i, p in enumerate(points):
        cells = [f"{sets[n]['J'][i]:.3g} / {sets[n]['peak_torque'][i]:.3g} / "
                 f"{sets[n]['torque_variation'][i]:.3g}" for n in names]
        lines.append(f"| {i} | {_fmt_scenario(p)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _limits(values) -> str:
    """A per-joint limit list as one number when all joints share it, else the list."""
    values = [float(v) for v in values]
    return f"{values[0]:g}" if len(set(values)) == 1 else "[" + ", ".join(f"{v:g}" for v in values) + "]"


def write_heldout_figure(heldout: dict, out: Path) -> str:
    """heldout.png: box plots over the held-out grid of J, peak |tau| and torque variation, one
    box per gain set."""
    sets = heldout["gain_sets"]
    fig = _figure(figsize=(12, 4))
    axes = fig.subplots(1, 3)
    for ax, (key, title) in zip(axes, (("J", "J (rad)"), ("peak_torque", "peak |tau| (N m)"),
                                       ("torque_variation", "torque variation (N m)"))):
        data = [np.asarray(s[key], dtype=float) for s in sets.values()]
        data = [d[np.isfinite(d)] for d in data]
        ax.boxplot(data, **{_boxplot_labels_kw(): list(sets)})
        ax.set_yscale("log")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.tick_params(axis="x", labelsize=8)
    fig.suptitle(f"Held-out grid: {heldout['count']} scenarios")
    fig.tight_layout()
    fig.savefig(out / "heldout.png", dpi=DPI)
    return "heldout.png"


def _boxplot_labels_kw() -> str:
    import matplotlib
    major, minor = (int(x) for x in matplotlib.__version__.split(".")[:2])
    return "tick_labels" if (major, minor) >= (3, 9) else "labels"


def pareto_markdown(front: dict) -> str:
    """The Pareto table from result.json's "pareto" record: per torque limit the best run's gains
    and its nominal J, peak |tau| and TV, then the marked reference points."""
    lines = ["### Pareto front (one search per objective.max_torque; metrics on the nominal scenario)", "",
             "| max_torque (N m) | J (rad) | peak abs(tau) (N m) | TV (N m) | feasible | gains |",
             "|---|---|---|---|---|---|"]
    for p in front["points"]:
        gains = ", ".join(f"{k} {v:.3g}" for k, v in p["gains"].items())
        lines.append(f"| {p['max_torque']:.4g} | {p['J']:.4g} | {p['peak_torque']:.4g} | "
                     f"{p['torque_variation']:.4g} | {'yes' if p['feasible'] else 'no'} | {gains} |")
    lines += ["", "| reference | J (rad) | peak abs(tau) (N m) | TV (N m) |", "|---|---|---|---|"]
    for name, p in front["references"].items():
        lines.append(f"| {name} | {p['J']:.4g} | {p['peak_torque']:.4g} | {p['torque_variation']:.4g} |")
    return "\n".join(lines) + "\n"


def write_pareto_figure(front: dict, out: Path) -> str:
    """pareto.png: J against peak |tau| and against torque variation, the front and the marked
    references (paper-tuned gains, baselines)."""
    fig = _figure(figsize=(11, 4.5))
    axes = fig.subplots(1, 2)
    pts = [p for p in front["points"] if np.isfinite(p["J"]) and p["feasible"]]
    out_pts = [p for p in front["points"] if np.isfinite(p["J"]) and not p["feasible"]]
    for ax, key, xlabel in ((axes[0], "peak_torque", "peak |tau| (N m)"),
                            (axes[1], "torque_variation", "torque variation (N m)")):
        if pts:
            order = np.argsort([p[key] for p in pts])
            xs = np.array([pts[i][key] for i in order])
            ys = np.array([pts[i]["J"] for i in order])
            ax.plot(xs, ys, "o-", label="tuned, feasible (one per max_torque)")
            for i in order:
                ax.annotate(f"{pts[i]['max_torque']:.3g}", (pts[i][key], pts[i]["J"]), fontsize=7,
                            xytext=(3, 3), textcoords="offset points")
        if out_pts:
            ax.plot([p[key] for p in out_pts], [p["J"] for p in out_pts], "x", color="0.5",
                    label="no feasible gains found (limit " + ", ".join(f"{p['max_torque']:.3g}" for p in out_pts) + " N m)")
        for marker, (name, p) in zip("s^vD*", front["references"].items()):
            ax.plot([p[key]], [p["J"]], marker, ms=8, label=name)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("J (rad)")
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7)
    fig.suptitle("Tracking error against torque: the front of the max_torque sweep")
    fig.tight_layout()
    fig.savefig(out / "pareto.png", dpi=DPI)
    return "pareto.png"
