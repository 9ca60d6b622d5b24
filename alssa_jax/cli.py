"""`alssa-tune`: run the gain search a config names, evaluate, and write the report.

    alssa-tune --config FILE [--out DIR] [--seed N] [--set section.key=value ...] [--quiet] [--force]

DIR (default runs/<config>-<time>) is written whole or not at all: everything goes to a hidden
sibling first, which is renamed into place at the end onto a name that must not exist (renameat2
RENAME_NOREPLACE), so it never replaces anything it did not create. `--force` replaces only a DIR
an earlier alssa-tune wrote (result.json signed `"written_by": "alssa-tune"`, nothing but its own
file names inside), and never /, $HOME, the current directory, the config's directory or a parent
of either. An empty directory given as DIR (mkdir out; alssa-tune --out out) is filled without
--force, if it is still the same empty directory at the end.

Exit codes: 0 done; 2 a bad input (config, --set, --seed, --out, devices), one line naming it,
found before any work; 3 the search found no candidate with a finite J (every rollout diverged),
nothing written; 130 / 143 SIGINT / SIGTERM: the run stops within about a second and leaves
nothing behind (no DIR, no partial folder, no parent folder it made). The work runs in a worker
thread; the signal handlers (main thread) only set a `threading.Event` that the search and every
stage check, so no exception is ever raised inside JAX/XLA. A second signal, or a worker that has
not stopped STOP_GRACE_S (0.6 s) after the first, cleans up and ends the process at once (`os._exit`); after an
interrupted run has cleaned up, further signals are ignored until the process exits.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import ctypes
import dataclasses
import errno
import json
import math
import os
import platform
import shutil
import signal
import stat
import sys
import threading
import time
import warnings
from pathlib import Path

from ._platform import cpu_name

EXIT_CONFIG = 2
EXIT_NO_FINITE = 3
EXIT_INTERRUPTED = 130            # 128 + SIGINT; SIGTERM gives 143
STOP_GRACE_S = 0.6                # after the first signal, how long the run may take to stop itself

# For the first output line's estimate only. The scan paths: search arm-steps per second measured
# on a 2-core CPU (peers.py).
CPU_ARM_STEPS_PER_S = {("mjx", "scan", "float64"): 1.9e5, ("chain", "scan", "float32"): 3.0e5}
# The one-kernel rollout on one H100 (../shared/gpu-records/2026-12-15-h100, float32): a step is
# latency-bound at 6.5 us up to about a thousand rollouts; 4.1e9 arm-steps/s at batch 65 536.
KERNEL_STEP_US, KERNEL_ARM_STEPS_PER_S = 6.5, 4.1e9


def _estimate_seconds(cfg) -> tuple[float, str]:
    """(the search's seconds, where), an estimate for the first output line (resolved cfg). The
    rollouts of an iteration run at once, so its steps follow one another: iterations x
    optimisers x steps, each native step a round per lanes x cores rollouts."""
    from . import auto

    sim = cfg.sim
    steps = cfg.search.iterations * max(1, len(cfg.search.optimizers)) * sim.num_steps
    if sim.executor == "native":
        return (steps * auto.native_step_us(cfg, sim.precision) * 1e-6,
                f"on this host's {auto.host_cores()} cores")
    if sim.executor == "kernel" and auto.platform() in auto.GPU_PLATFORMS:
        return (max(steps * KERNEL_STEP_US * 1e-6, cfg.arm_steps() / KERNEL_ARM_STEPS_PER_S),
                "on an H100")
    rate = CPU_ARM_STEPS_PER_S.get((sim.backend, sim.executor, sim.precision), 1.8e5)
    return cfg.arm_steps() / rate, "on a 2-core CPU"


class _Parser(argparse.ArgumentParser):
    def error(self, message):     # one line, exit 2 (argparse prints the whole usage otherwise)
        self.exit(EXIT_CONFIG, f"alssa-tune: error: {message} (see alssa-tune --help)\n")

    def parse_known_args(self, args=None, namespace=None):
        """An unknown option is named first (argparse would first say that --config is missing
        when it was mistyped), with the known option it is closest to."""
        import difflib

        known = [o for action in self._actions for o in action.option_strings]
        for arg in sys.argv[1:] if args is None else args:
            if arg == "--":
                break
            option = arg.split("=", 1)[0]
            if option.startswith("-") and len(option) > 1 and not option[1:2].isdigit() \
                    and option not in known and not any(k.startswith(option) for k in known):
                close = difflib.get_close_matches(option, known, n=1)
                self.error(f"unknown option {option}" + (f" (did you mean {close[0]}?)" if close else ""))
        return super().parse_known_args(args, namespace)


def _version() -> str:
    """alssa-tune's --version line: this package's version and what it runs on (read from the
    installed distributions' metadata: nothing is imported)."""
    from importlib import metadata

    from . import __version__

    def installed(name: str) -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "not installed"

    deps = ", ".join(f"{name} {installed(name)}" for name in ("jax", "jaxlib", "mujoco"))
    return f"alssa-tune {__version__} ({deps}; Python {platform.python_version()})"


class _VersionAction(argparse.Action):
    """--version: print _version() and exit 0 (worked out only when asked: 30 ms of metadata)."""

    def __init__(self, option_strings, dest, **kwargs):
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="print the version of alssa-tune and of what it runs on, and exit")

    def __call__(self, parser, namespace, values, option_string=None):
        with contextlib.suppress(OSError):  # to stdout, as argparse's own; a closed reader: quiet
            sys.stdout.write(_version() + "\n")
            sys.stdout.flush()
        parser.exit(0)


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="alssa-tune", description="Tune the sliding-mode controller gains of the "
                 "IRB120 arm with ALSSA and other optimisers over batched rollouts.")
    ap.add_argument("--version", action=_VersionAction)
    ap.add_argument("--config", required=True, help="TOML config (see configs/)")
    ap.add_argument("--out", help="output directory (default: runs/<config>-<time>)")
    ap.add_argument("--seed", type=int, help="search seed (overrides search.seed)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override one config value, TOML syntax (repeatable)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--force", action="store_true",
                    help="replace an existing DIR, only if an earlier alssa-tune wrote it")
    return ap


def _fail(msg: str, code: int = EXIT_CONFIG) -> int:
    print(f"alssa-tune: error: {msg}", file=sys.stderr)
    return code


class Interrupted(Exception):
    """The stop event was set (a signal): the run ends between stages."""


class NoFiniteCandidate(Exception):
    """Every candidate of the search scored +inf."""


class _RunState:
    """What the signal handlers need: the stop event and what to remove."""

    def __init__(self):
        self.stop = threading.Event()
        self.signum: int | None = None
        self.tmp: Path | None = None
        self.created: list[Path] = []
        self.working = False      # the run's worker thread has started

    def exit_code(self) -> int:
        return 128 + (self.signum or signal.SIGINT)

    def handler(self, signum, frame) -> None:
        """First signal: set the event (before the run's worker starts, nothing needs stopping:
        clean up and end now). Second: clean up and end the process now."""
        if self.stop.is_set():
            self.hard_exit(128 + signum)
        self.signum = signum
        self.stop.set()
        if not self.working:      # importing, reading the config, checking --out
            self.hard_exit(128 + signum, b"\nalssa-tune: interrupted; nothing was written\n")

    def hard_exit(self, code: int,
                  message: bytes = b"\nalssa-tune: interrupted; stopped at once, nothing was written\n") -> None:
        if self.tmp is not None:
            _clean(self.tmp, self.created)
        # os._exit skips atexit: stop the C builds in flight here. The module may be half
        # imported (a signal during its import): then nothing of it has started a build.
        stop_builds = getattr(sys.modules.get("alssa_jax.toolchain"), "stop_builds", None)
        if stop_builds is not None:
            with contextlib.suppress(Exception):
                stop_builds()
        with contextlib.suppress(OSError):          # stderr may be a closed pipe
            os.write(2, message)
        os._exit(code)


def _start_host_only(cfg) -> str | None:
    """auto.host_only's reason, JAX restricted to its CPU backend for the run; None: unchanged."""
    from . import auto

    why = auto.host_only(cfg)
    if why:
        import jax

        jax.config.update("jax_platforms", "cpu")
    return why


def _one_line(text: str, limit: int = 400) -> str:
    """text on one line (whitespace runs as one space), at most `limit` characters."""
    line = " ".join(str(text).split())
    return line if len(line) <= limit else line[:limit - 3] + "..."


def _start_backends() -> str | None:
    """Start JAX's backends now (they start once a process), and say what went wrong as lines,
    not JAX's log: a plugin that failed to start (jax[cuda12] without a GPU or driver) is one
    warning; no backend at all (JAX_PLATFORMS naming a platform this host has not) is the error
    returned (None: started)."""
    import logging

    import jax

    class Keep(logging.Handler):
        def __init__(self):
            super().__init__(logging.WARNING)
            self.lines: list[str] = []

        def emit(self, record):
            why = record.exc_info[1] if record.exc_info else None
            self.lines.append(_one_line(record.getMessage() + (f": {why}" if why else "")))

    logger = logging.getLogger("jax._src.xla_bridge")
    kept, propagate = Keep(), logger.propagate
    logger.addHandler(kept)
    logger.propagate = False
    try:
        jax.devices()
    except Exception as exc:              # RuntimeError, or JAX's own assertion after a failed plugin
        said = "; ".join([str(exc)] if str(exc).strip() else kept.lines) or type(exc).__name__
        platforms = jax.config.jax_platforms or os.environ.get("JAX_PLATFORMS", "")
        return (f"JAX_PLATFORMS = {platforms!r}: JAX could not start it ({_one_line(said)}); allowed: "
                f"a platform this host has (cpu, cuda, rocm, tpu), or unset to let JAX choose")
    finally:
        logger.removeHandler(kept)
        logger.propagate = propagate
    for line in dict.fromkeys(kept.lines):
        print(f"alssa-tune: warning: {line}; JAX runs on {jax.default_backend()} "
              f"(JAX_PLATFORMS=cpu skips the plugin)", file=sys.stderr)
    return None


def _device_problem(cfg) -> str | None:
    """search.devices against the visible devices (imports JAX)."""
    if cfg.search.devices <= 1:
        return None
    import jax

    n = jax.device_count()
    if cfg.search.devices > n:
        return (f"search.devices: {cfg.search.devices} requested, {n} visible "
                f"({jax.default_backend()}); use 0 (all) or at most {n}")
    return None


def _estimate_line(cfg, config_path: str) -> str:
    """The first output line: which config, how big, and a run-time estimate (resolved cfg)."""
    se = cfg.search
    arm_steps = cfg.arm_steps()
    est, where = _estimate_seconds(cfg)
    est_s = ("under 1 s" if est < 1 else f"about {est:.0f} s" if est < 120
             else f"about {est / 60:.0f} min" if est < 7200 else f"about {est / 3600:.1f} h")
    optimizers = ", ".join(se.optimizers) if se.optimizers else se.optimizer
    return (f"alssa-tune: {config_path}: {se.controller} by {optimizers}, N = {se.population}, "
            f"T = {se.iterations}, runs = {se.runs}, {cfg.sim.horizon:g} s at dt = {cfg.sim.dt:g} s: "
            f"{arm_steps:.3g} arm-steps, search {est_s} {where} (estimate, plus compilation)")


class _PipeSafe:
    """sys.stdout / sys.stderr during a run: a reader that went away (alssa-tune ... | head -1)
    ends the printing, not the run, which still writes DIR. The first BrokenPipeError points the
    stream's file descriptor at /dev/null (so nothing fails at exit either)."""

    def __init__(self, stream):
        self._stream = stream
        self._gone = False

    def write(self, text):
        if not self._gone:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._drop()
        return len(text)

    def flush(self):
        if not self._gone:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._drop()

    def _drop(self):
        self._gone = True
        with contextlib.suppress(Exception):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning during a run as one line, `alssa-tune: warning: ...` (not Python's file:line and
    source line)."""
    with contextlib.suppress(OSError, ValueError):
        (file or sys.stderr).write(f"alssa-tune: warning: {message}\n")


def main(argv: list[str] | None = None) -> int:
    # alssa-tune renders nothing with MuJoCo: without this, `import mujoco` loads glfw, whose
    # import runs a Python subprocess (a library version check) that costs 0.3 s and, when a
    # Ctrl-C during the import ends this process first, prints a BrokenPipeError traceback
    os.environ.setdefault("MUJOCO_GL", "disable")
    args = _parser().parse_args(argv)
    state = _RunState()
    streams = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _PipeSafe(sys.stdout), _PipeSafe(sys.stderr)
    show_warning, warnings.showwarning = warnings.showwarning, _show_warning
    previous = _install_handlers(state)     # from here on a signal only sets state.stop
    try:
        return _main(args, state)
    finally:
        sys.stdout, sys.stderr = streams
        warnings.showwarning = show_warning
        if state.stop.is_set() and previous:
            # interrupted and cleaned up: the process is about to exit; a late second signal must
            # not kill it during interpreter shutdown (which resets Python handlers, not SIG_IGN)
            _restore_handlers({sig: signal.SIG_IGN for sig in previous})
        else:
            _restore_handlers(previous)


def console() -> None:
    """The `alssa-tune` command: main(), then the exit handlers (atexit: JAX's clean-up, the C
    builds' and matplotlib's), then the process ends without the interpreter's teardown of the
    run's objects, modules and XLA's threads (0.3-0.45 s of every run on a 2-core CPU, and of the
    time from Ctrl-C to exit). Everything is written, renamed into place and closed by then; an
    exception or argparse's SystemExit propagates as usual."""
    import atexit

    code = main()
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):      # a closed pipe (alssa-tune | head)
            stream.flush()
    os._exit(code)


def _interrupted(state: _RunState) -> int:
    _clean(state.tmp, state.created)
    print("\nalssa-tune: interrupted; nothing was written", file=sys.stderr)
    return state.exit_code()


def _main(args, state: _RunState) -> int:
    from . import ConfigError, load_config  # imported here so --help stays instant
    from .auto import resolve

    overrides = list(args.set) + ([f"search.seed={args.seed}"] if args.seed is not None else [])
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        return _fail(str(exc))
    host_only = _start_host_only(cfg)      # before anything starts JAX's backends
    problem = _start_backends() or _device_problem(cfg)
    if problem:
        return _fail(problem)
    out = Path(args.out) if args.out else Path("runs") / f"{Path(args.config).stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}-{int(time.time() * 1e3)}"
    try:                       # every --out problem is found here, before any work
        empty_out = check_out(out, Path(args.config), args.force)
        state.tmp = tmp
        state.created = make_parents(out)
        tmp.mkdir()
    except OutError as exc:
        return _fail(str(exc))
    except OSError as exc:
        _clean(tmp, state.created)
        return _fail(f"--out {out}: cannot be created: {exc.strerror or exc}")
    if state.stop.is_set():
        return _interrupted(state)
    cfg, resolution = resolve(cfg)         # sim.* = "auto" -> this host's fastest validated path
    if host_only:
        resolution = dataclasses.replace(resolution, reason=f"{host_only}; {resolution.reason}")
    print(_estimate_line(cfg, args.config), flush=True)
    print(f"alssa-tune: {resolution.line()}", flush=True)

    outcome: dict = {}

    def work():
        try:
            outcome["summary"] = _run(cfg, tmp, quiet=args.quiet, stop=state.stop,
                                      resolution=resolution)
        except BaseException as exc:   # handed to the main thread
            outcome["error"] = exc

    worker = threading.Thread(target=work, name="alssa-tune-run", daemon=True)
    state.working = True
    worker.start()
    deadline = None
    while worker.is_alive():           # the main thread stays in Python, so signals act at once
        worker.join(0.05)
        if state.stop.is_set():
            deadline = deadline or time.monotonic() + STOP_GRACE_S
            if time.monotonic() > deadline:
                state.hard_exit(state.exit_code())
    error = outcome.get("error")
    if state.stop.is_set() or isinstance(error, Interrupted):
        return _interrupted(state)
    if error is not None:
        _clean(tmp, state.created)
        if isinstance(error, NoFiniteCandidate):
            return _fail(str(error), EXIT_NO_FINITE)
        if isinstance(error, ConfigError):
            return _fail(str(error))
        raise error
    try:
        finish_out(tmp, out, args.force, empty_out)
    except OutError as exc:
        return _fail(str(exc))
    print(outcome["summary"])
    print(f"wrote {out}/")
    return 0


def _install_handlers(state: _RunState) -> dict:
    """SIGINT/SIGTERM -> state.handler (main thread only); returns the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    return {sig: signal.signal(sig, state.handler) for sig in (signal.SIGINT, signal.SIGTERM)}


def _restore_handlers(previous: dict) -> None:
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def _clean(tmp: Path | None, created: list[Path]) -> None:
    """Remove this run's partial folder and the parents it created (if still empty)."""
    for _ in range(3 if tmp is not None else 0):           # a worker may still be writing into it
        shutil.rmtree(tmp, ignore_errors=True)
        if not tmp.exists():
            break
    for parent in reversed(created):
        with contextlib.suppress(OSError):
            parent.rmdir()


# -- the output directory: never replace or delete what alssa-tune did not write -------------

SIGNATURE = "alssa-tune"        # result.json's "written_by": marks a DIR an earlier run wrote
OUTPUT_FILES = frozenset({"config.toml", "result.json", "history.csv", "tables.md", "torques.png",
                          "position.png", "position_error.png", "velocity.png",
                          "velocity_error.png", "convergence.png", "heldout.png", "pareto.png"})
_RENAME_NOREPLACE = 1           # linux renameat2 flag
_AT_FDCWD = -100


class OutError(Exception):
    """A --out target alssa-tune must not write or replace; one line naming it."""


def _is_written_by_us(path: Path) -> bool:
    """True if path is a real directory holding only files alssa-tune writes, its result.json signed."""
    if path.is_symlink() or not path.is_dir():
        return False
    names = {p.name for p in path.iterdir()}
    if "result.json" not in names or not names <= OUTPUT_FILES:
        return False
    if any((path / n).is_symlink() or not (path / n).is_file() for n in names):
        return False
    try:
        return json.loads((path / "result.json").read_text()).get("written_by") == SIGNATURE
    except (OSError, ValueError, AttributeError):
        return False


def _protected(out: Path, config: Path) -> str | None:
    """Why out may never be replaced (/, $HOME, the cwd, a parent of the cwd or the config), else None."""
    target = out.resolve()
    if target == Path(target.anchor):
        return "is the file-system root"
    if target == Path.home().resolve():
        return "is your home directory"
    for what, p in (("the current directory", Path.cwd().resolve()),
                    ("the config's directory", config.resolve().parent)):
        if target == p:
            return f"is {what}"
        if target in p.parents:
            return f"is a parent of {what}"
    return None


def _empty_dir_id(path: Path) -> tuple[int, ...] | None:
    """(st_dev, st_ino, st_ctime_ns) of path if it is a real, empty directory, else None (the
    change time tells a directory made anew under a reused inode number, or touched since)."""
    try:
        st = os.lstat(path)
        if not stat.S_ISDIR(st.st_mode):
            return None
        with os.scandir(path) as entries:
            if any(entries):
                return None
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_ctime_ns


def check_out(out: Path, config: Path, force: bool) -> tuple[int, ...] | None:
    """Refuse, before any work, a --out that cannot be written or must not be replaced.

    Returns the identity (_empty_dir_id) of an empty directory the user gave as --out, which the
    run may fill (nothing in it to lose), else None."""
    why = _protected(out, config)
    if why:
        raise OutError(f"--out {out}: {why}; alssa-tune never replaces it")
    if out.is_symlink():
        raise OutError(f"--out {out}: is a symbolic link; give a new directory")
    empty = _empty_dir_id(out)
    if out.exists() and empty is None:
        if not out.is_dir():
            raise OutError(f"--out {out}: exists and is not a directory; give a new directory")
        if not force:
            raise OutError(f"--out {out}: already exists (use --force to replace a directory "
                           "an earlier alssa-tune wrote)")
        if not _is_written_by_us(out):
            raise OutError(f"--out {out}: --force replaces only a directory an earlier alssa-tune "
                           "wrote (its files only, result.json signed); this one is not, so it is "
                           "left alone")
    for parent in out.absolute().parents:
        if parent.exists() or parent.is_symlink():
            if not parent.is_dir():
                raise OutError(f"--out {out}: {parent} is not a directory")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise OutError(f"--out {out}: {parent} is not writable")
            break
    return empty


def make_parents(path: Path) -> list[Path]:
    """mkdir -p path's parent; returns the directories created (deepest last)."""
    created = []
    for parent in reversed(path.absolute().parents):
        if not parent.exists():
            parent.mkdir()
            created.append(parent)
    return created


def rename_noreplace(src: Path, dst: Path) -> None:
    """Rename src to dst, atomically failing with FileExistsError if dst exists (never replaces)."""
    libc_rename = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if libc_rename is not None:
        rc = libc_rename(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), _RENAME_NOREPLACE)
        if rc == 0:
            return
        err = ctypes.get_errno()
        if err == errno.EEXIST:
            raise FileExistsError(err, os.strerror(err), str(dst))
        if err not in (errno.ENOSYS, errno.EINVAL):      # EINVAL: the file system lacks the flag
            raise OSError(err, os.strerror(err), str(dst))
    # no renameat2: mkdir(dst) claims the name atomically, then an empty dst is replaced by rename
    os.mkdir(dst)
    os.rename(src, dst)


def finish_out(tmp: Path, out: Path, force: bool, empty: tuple[int, ...] | None = None) -> None:
    """Move the finished run from tmp to out, replacing only a DIR an earlier alssa-tune wrote,
    or the empty directory `empty` (check_out's identity of it) the user gave before the run.

    Never replaces what this run did not create: a DIR that appeared during the run, one whose
    contents changed from alssa-tune's, or a given empty one that is no longer the same empty
    directory, is left alone and this run's files stay in tmp (OutError).
    """
    kept = f"this run's files are in {tmp}"
    if empty is not None:
        if _empty_dir_id(out) != empty:
            raise OutError(f"--out {out}: changed during the run (no longer the empty directory "
                           f"it was); left alone; {kept}")
        try:                # rename(2) replaces an empty directory only: ENOTEMPTY if one appeared
            os.rename(tmp, out)
        except OSError as exc:
            raise OutError(f"--out {out}: changed during the run; left alone; {kept}") from exc
        return
    old = None
    if force and (out.exists() or out.is_symlink()):
        if not _is_written_by_us(out):
            raise OutError(f"--out {out}: changed during the run and is no longer a directory "
                           f"alssa-tune wrote; left alone; {kept}")
        old = out.parent / f".{out.name}.old-{os.getpid()}-{int(time.time() * 1e3)}"
        rename_noreplace(out, old)
        if not _is_written_by_us(old):       # changed between the check and the move: put it back
            rename_noreplace(old, out)
            raise OutError(f"--out {out}: changed during the run; left alone; {kept}")
    try:
        rename_noreplace(tmp, out)
    except FileExistsError:
        raise OutError(f"--out {out}: appeared during the run (not made by this run); left alone; "
                       f"{kept}") from None
    if old is not None:                      # only alssa-tune's own file names, then the empty dir
        for name in OUTPUT_FILES:
            with contextlib.suppress(FileNotFoundError):
                (old / name).unlink()
        with contextlib.suppress(OSError):
            old.rmdir()


def _versions() -> dict:
    import jax
    import mujoco

    return {"python": platform.python_version(), "jax": jax.__version__, "mujoco": mujoco.__version__,
            "alssa_jax": __import__("alssa_jax").__version__}


def strict_json(value):
    """value with every non-finite float replaced by None (JSON null), numpy scalars as Python."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _run(cfg, out: Path, quiet: bool, stop: threading.Event | None = None, *,
         resolution=None) -> str:
    """The search, the three trajectories (always float64: auto.evaluation_config), and every
    file of DIR written into out (the partial folder). Checks `stop` between stages (raises
    Interrupted); NoFiniteCandidate if every candidate scored +inf. resolution: cfg's
    auto.Resolution (None: resolved here). Returns the summary text."""
    stop = stop or threading.Event()

    def check():
        if stop.is_set():
            raise Interrupted()

    import jax
    import numpy as np

    from . import host_ffi
    from .auto import evaluation_config, resolve
    from .config import to_toml
    from .report import (heldout_markdown, label, optimizer_comparison, pareto_markdown,
                         tables_markdown, write_figures, write_heldout_figure, write_pareto_figure)
    from .rollout import get_engine, metrics_from_trajectory
    from .refine import refine_markdown, refine_record
    from .search import iterations_to_within, run_search
    from .sharding import use_devices

    if resolution is None:
        cfg, resolution = resolve(cfg)
    engine = get_engine(cfg)
    evaluator = get_engine(evaluation_config(cfg))   # the same engine when the search is float64
    controller = cfg.search.controller
    optimizers = list(cfg.search.optimizers) or [cfg.search.optimizer]
    devices = contextlib.nullcontext() if cfg.search.devices == 1 else use_devices(cfg.search.devices)
    evaluated = [n for n in cfg.report.baselines if n != controller] + [controller]
    precompile = (_precompile_trajectories(evaluator, evaluated, side_by_side=_compile_side_by_side())
                  if overlap_compile() else None)
    t_start = time.perf_counter()
    results = {}
    with devices:
        for name in optimizers:
            check()
            results[name] = run_search(engine, controller, name, quiet=quiet, label=f"{name} ",
                                       stop=stop)
            check()
    main = results[optimizers[0]]
    if not np.any(np.isfinite(main.best_objective)):
        raise NoFiniteCandidate(
            f"no candidate had a finite J: every rollout of the search diverged or went NaN "
            f"(sim.divergence_threshold = {cfg.sim.divergence_threshold:g}, search bounds, "
            f"plant.armature, sim.dt); nothing was written")
    best_run = int(np.argmin(main.best_objective))
    best = dict(zip(main.gain_names, map(float, main.best_gains[best_run])))

    to_1pct = {name: iterations_to_within(r.history_best) for name, r in results.items()}
    runs = []
    for name, r in results.items():
        for k, seed in enumerate(r.seeds):
            runs.append({"optimizer": name, "seed": seed, "best_objective": float(r.best_objective[k]),
                         "best_iteration": int(r.best_iteration[k]),
                         "iterations_to_1pct": int(to_1pct[name][k]),
                         "best_gains": dict(zip(r.gain_names, map(float, r.best_gains[k])))})

    # Full trajectories, float64: the tuned controller and the baselines at their config gains.
    t_evaluation = time.perf_counter()
    if precompile is None:           # the search is over and its cores free: side by side now
        precompile = _precompile_trajectories(evaluator, evaluated, side_by_side=True)
    while precompile.is_alive():     # compiled in threads; their errors resurface below
        check()
        precompile.join(0.05)
    trajs, metrics = {}, {}
    for name in cfg.report.baselines:
        if name != controller:
            check()
            trajs[name] = evaluator.trajectory(name)
    check()
    trajs[controller] = evaluator.trajectory(controller, best)
    trajs = {n: type(t)(*map(np.asarray, jax.device_get(t))) for n, t in trajs.items()}
    for n, tr in trajs.items():
        metrics[n] = metrics_from_trajectory(tr.e, tr.tau, evaluator.task.steady_start)
    evaluation_seconds = time.perf_counter() - t_evaluation
    heldout = pareto = None
    if cfg.scenarios.heldout:
        check()
        heldout = _heldout(engine, evaluator, controller, optimizers[0], best, quiet, stop)
    if cfg.objective.max_torque_sweep:
        check()
        pareto = _pareto(engine, controller, main)
    wall = time.perf_counter() - t_start

    comparison = []
    for name, r in results.items():
        its, finals = to_1pct[name], np.asarray(r.best_objective, float)
        # a run with no finite J makes the mean +inf and its spread undefined: +inf (null), no NaN
        spread = float(np.std(finals)) if np.isfinite(finals).all() else float("inf")
        comparison.append({"optimizer": name, "runs": len(r.seeds),
                           "final_mean": float(np.mean(finals)), "final_std": spread,
                           "best": float(np.min(finals)),
                           "iters_mean": float(np.mean(its)), "iters_std": float(np.std(its))})

    check()
    (out / "config.toml").write_text(to_toml(cfg, relative_to=out))   # out and DIR are siblings
    result = {
        "written_by": SIGNATURE,
        "controller": controller, "optimizer": optimizers[0],
        "seed": int(main.seeds[best_run]), "base_seed": cfg.search.seed,
        "best_gains": best, "best_objective": float(main.best_objective[best_run]),
        "best_iteration": int(main.best_iteration[best_run]), "best_run": best_run,
        "compile_seconds": {n: r.compile_seconds for n, r in results.items()},
        "run_seconds": {n: r.run_seconds for n, r in results.items()},
        "evaluation_seconds": evaluation_seconds,   # the trajectories, their compilation included
        "wall_seconds": wall,
        "device": getattr(jax.devices()[0], "device_kind", str(jax.devices()[0])),
        "platform": engine.platform,               # where the search ran (native: the host CPU)
        "num_devices": cfg.search.devices or jax.device_count(),
        "host_cpu": cpu_name(), "cpu_count": os.cpu_count(),
        "versions": _versions(),
        "population": cfg.search.population, "iterations": cfg.search.iterations,
        "horizon": cfg.sim.horizon, "dt": cfg.sim.dt, "precision": cfg.sim.precision,
        "resolved": resolution.as_dict(),          # the search's [sim] path and why
        "host_calls": host_ffi.summary(),          # FFI calls (cacheable) or Python callbacks
        "evaluation": _evaluation_record(evaluator),
        "runs": runs, "optimizer_summary": comparison,
        "refinement": refine_record(main.refinement, main.gain_names),
        "metrics": {n: {f: np.asarray(getattr(m, f)).tolist() for f in m._fields} for n, m in metrics.items()},
        "objective": {"aggregate": cfg.objective.aggregate, "cvar_level": cfg.objective.cvar_level,
                      "max_torque": list(cfg.objective.max_torque),
                      "scenarios": max(1, cfg.scenarios.count)},
        "heldout": heldout, "pareto": pareto,
    }
    (out / "result.json").write_text(json.dumps(strict_json(result), indent=2, allow_nan=False))
    with open(out / "history.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["optimizer", "seed", "iteration", "best_J", "median_J", *main.gain_names])
        for name, r in results.items():
            for k, seed in enumerate(r.seeds):
                for t in range(r.history_best.shape[0]):
                    w.writerow([name, seed, t, repr(float(r.history_best[t, k])),
                                repr(float(r.history_median[t, k])),
                                *(repr(float(x)) for x in r.history_food[t, k])])
    check()
    tables = tables_markdown(metrics, controller, cfg.sim.horizon, best,
                             steady_state_start=cfg.task.steady_state_start)
    tables += refine_markdown(main.refinement, main.gain_names)
    if len(results) > 1 or len(main.seeds) > 1:
        tables += "\n### Optimisers (per-run finals in result.json)\n\n" + optimizer_comparison(comparison) + "\n"
    if heldout is not None:
        tables += "\n" + heldout_markdown(heldout)
    if pareto is not None:
        tables += "\n" + pareto_markdown(pareto)
    (out / "tables.md").write_text(tables)
    if cfg.report.figures:
        write_figures(trajs, main.history_best[:, best_run], out, stop=stop)
        check()
        if heldout is not None:
            write_heldout_figure(heldout, out)
        if pareto is not None:
            write_pareto_figure(pareto, out)
    check()

    seed_s = (f"seed {result['seed']}" if len(main.seeds) == 1
              else f"seed {result['seed']}, best of seeds {main.seeds[0]}..{main.seeds[-1]}")
    lines = [f"{label(controller)} tuned by {optimizers[0]} ({seed_s}, "
             f"N = {cfg.search.population}, T = {cfg.search.iterations}, runs = {len(main.seeds)}) "
             f"on {result['platform']} ({cfg.sim.backend}, {cfg.sim.executor}, {cfg.sim.precision}): "
             f"wall {wall:.1f} s (compile {main.compile_seconds:.1f} s, search "
             f"{main.run_seconds:.1f} s, "
             + (f"refinement {main.refinement.seconds:.1f} s, " if main.refinement is not None else "")
             + f"float64 evaluation {evaluation_seconds:.1f} s)",
             "best gains: " + ", ".join(f"{k} = {v:.4g}" for k, v in best.items()),
             f"best J = {result['best_objective']:.4e} rad at iteration {result['best_iteration']}", "",
             f"{'controller':<28}{'J (rad)':>12}{'ss mean|e|':>12}{'ss max|e|':>12}{'peak|tau|':>11}"]
    for n, m in metrics.items():
        lines.append(f"{label(n):<28}{float(m.objective):>12.4e}{np.max(m.steady_mean_error):>12.3e}"
                     f"{np.max(m.steady_max_error):>12.3e}{np.max(m.peak_torque):>11.3g}")
    if len(comparison) > 1 or len(main.seeds) > 1:
        lines += ["", optimizer_comparison(comparison)]
    if heldout is not None:
        lines += ["", f"held-out grid, {heldout['count']} scenarios: "
                  f"{'gains':<16}{'median J':>11}{'worst J':>11}{'worst peak':>11}"
                  f"{'saturated':>10}{'infeasible':>11}{'nominal J':>11}"]
        for n, rec in heldout["gain_sets"].items():
            lines.append(f"{'':<34}{n:<16}{np.median(rec['J']):>11.4e}{np.max(rec['J']):>11.4e}"
                         f"{np.max(rec['peak_torque']):>11.4g}{rec['saturated']:>10}"
                         f"{rec['infeasible']:>11}{heldout['nominal'][n]['J']:>11.4e}")
    if pareto is not None:
        lines += ["", "Pareto front (nominal scenario): max_torque -> J, peak |tau|"]
        lines += [f"  {p['max_torque']:>8.4g} N m -> J {p['J']:.4e}, peak {p['peak_torque']:.4g}"
                  for p in pareto["points"]]
    return "\n".join(lines)


def _evaluation_record(evaluator) -> dict:
    """The float64 evaluation's path in a record: its [sim] backend, executor and precision, and
    the platform its programs ran on (native: the host CPU, also on a GPU host)."""
    sim = evaluator.cfg.sim
    return {"backend": sim.backend, "executor": sim.executor, "precision": sim.precision,
            "platform": evaluator.platform}


def overlap_compile() -> bool:
    """Whether alssa-tune compiles the float64 trajectories while the search runs: yes, unless
    ALSSA_JAX_OVERLAP_COMPILE=0 (then after the search, side by side). Even on a 2-core CPU,
    where the compile takes a core from the search for a while, overlapping won (2-core AMD
    EPYC, empty caches / second run, process wall: paper.toml 25.4 -> 22.3 s / 18.8-19.3 -> 19.0-19.4 s,
    smoke.toml 12.1 -> 9.9 s / 7.1 -> 7.0 s, smoke with the scan executor 20.8 -> 17.4 s /
    17.0 -> 16.6 s): the compile's seconds hide behind the search's, and it costs the search
    less than it saves."""
    return os.environ.get("ALSSA_JAX_OVERLAP_COMPILE") != "0"


def _compile_side_by_side() -> bool:
    """Whether the trajectories compile in parallel threads (beside a GPU search)."""
    import jax

    return jax.default_backend() != "cpu"


def _precompile_trajectories(evaluator, names, *, side_by_side: bool) -> threading.Thread:
    """A daemon thread that compiles each controller's float64 trajectory
    (Engine.compile_trajectory). side_by_side (beside a GPU search, and after any search): one
    thread a controller: XLA and the C compiler run without the GIL, so they overlap (three
    took 6.5 s side by side against 7.9 s one after another on a 2-core CPU, paper.toml's scan
    trajectories; the native C ones 7.0 s against 8.5 s on this 2-core AMD EPYC, empty caches);
    else (beside a CPU search) one after another, to leave the search its cores. Then it imports
    matplotlib for the figures (report.preload). A failure is left for the real call to report."""
    def one(name):
        try:
            evaluator.compile_trajectory(name)
        except Exception:   # noqa: BLE001 (the trajectory call itself raises it again)
            pass

    def work():
        if not side_by_side:
            for name in names:
                one(name)
        else:
            threads = [threading.Thread(target=one, args=(name,), name=f"alssa-tune-compile-{name}",
                                        daemon=True) for name in names]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join()
        # then matplotlib for the figures (0.4-0.5 s of import), still during a long search
        with contextlib.suppress(Exception):
            from .report import preload
            preload()

    thread = threading.Thread(target=work, name="alssa-tune-precompile", daemon=True)
    thread.start()
    return thread


def _heldout(engine, evaluator, controller: str, optimizer: str, tuned: dict, quiet: bool,
             stop) -> dict:
    """The held-out record: the tuned, the paper's tuned (alssa_rbftsm only) and the
    nominal-tuned gains on scenarios.grid and on the nominal scenario. The nominal-tuned gains
    are the best of a second search on `engine` (the search's path) with the same optimiser,
    seeds, N, T and bounds on the nominal scenario alone (S = 1: 1/S of the robust search's
    rollouts); when the search itself is nominal (scenarios.count = 0) they are the tuned gains.
    Every gain set is then evaluated by `evaluator` (float64, the trajectories' engine) in one
    batch: the same plant, drive saturation (plant.torque_limit), horizon and precision for all."""
    import dataclasses

    import numpy as np

    from .objective import max_torque_of
    from .rollout import get_engine
    from .scenarios import (applied_fields, evaluate_gain_sets, heldout_table, nominal_table,
                            table_points)
    from .search import run_search

    cfg = engine.cfg
    gain_sets = {"tuned": np.array(list(tuned.values()))}
    if controller == "alssa_rbftsm":
        gain_sets["paper_tuned"] = np.array(list(cfg.gains.paper_tuned.values()))
    nominal_search = None
    if cfg.scenarios.count > 0:
        nominal = get_engine(cfg.replace(scenarios=dataclasses.replace(cfg.scenarios, count=0)))
        r = run_search(nominal, controller, optimizer, quiet=quiet, label="nominal ", stop=stop)
        k = int(np.argmin(r.best_objective))
        gain_sets["nominal_tuned"] = r.best_gains[k]
        nominal_search = {"best_objective": float(r.best_objective[k]),
                          "run_seconds": r.run_seconds, "compile_seconds": r.compile_seconds}
    table = heldout_table(cfg)
    limit = max_torque_of(cfg)
    sets = evaluate_gain_sets(evaluator, controller, gain_sets, table, max_torque=limit)
    at_nominal = evaluate_gain_sets(evaluator, controller, gain_sets, nominal_table(cfg),
                                    max_torque=limit)
    names = engine.controllers[controller].gain_names
    return {"count": len(table_points(table)), "fields": list(table),
            "applied_fields": list(applied_fields(table)), "scenarios": table_points(table),
            "gains": {n: dict(zip(names, map(float, g))) for n, g in gain_sets.items()},
            "nominal_tuned_is_tuned": cfg.scenarios.count == 0, "nominal_search": nominal_search,
            "evaluation": _evaluation_record(evaluator),
            "torque_limit": list(cfg.plant.torque_limit), "max_torque": list(cfg.objective.max_torque),
            "gain_sets": sets,
            "nominal": {n: {"J": v["J"][0], "peak_torque": v["peak_torque"][0],
                            "torque_variation": v["torque_variation"][0]}
                        for n, v in at_nominal.items()}}


def _pareto(engine, controller: str, result) -> dict:
    """The Pareto record of a max_torque sweep: per limit, the best run's gains and their J,
    peak |tau| and TV on the nominal scenario; the paper's tuned gains and the report's
    baselines at their config gains as references."""
    import numpy as np

    from .objective import is_feasible

    cfg = engine.cfg
    limits = result.max_torque[:, 0]
    names = engine.controllers[controller].gain_names
    chosen = []
    for limit in dict.fromkeys(limits.tolist()):
        runs = np.flatnonzero(limits == limit)
        chosen.append((limit, int(runs[np.argmin(result.best_objective[runs])])))
    gains = np.stack([result.best_gains[k] for _, k in chosen])
    paper = controller == "alssa_rbftsm"
    if paper:                        # the paper's tuned gains in the same batch (one compile)
        gains = np.concatenate([gains, [list(cfg.gains.paper_tuned.values())]])
    m = engine.evaluate(controller, gains)

    def point(m, i):
        return {"J": float(np.asarray(m.objective)[i]),
                "peak_torque": float(np.max(np.asarray(m.peak_torque)[i])),
                "torque_variation": float(np.sum(np.asarray(m.torque_variation)[i]))}

    points = []
    for i, (limit, k) in enumerate(chosen):
        p = point(m, i)
        points.append({"max_torque": limit, "run": k, "fitness": float(result.best_objective[k]),
                       "feasible": bool(is_feasible(result.best_objective[k], max(1, cfg.scenarios.count))),
                       "gains": dict(zip(names, map(float, gains[i]))), **p})
    refs = {"paper_tuned": point(m, len(chosen))} if paper else {}
    for b in cfg.report.baselines:
        if b != controller:
            g = np.array([list(getattr(cfg.gains, b).values())])
            refs[b] = point(engine.evaluate(b, g), 0)
    return {"points": points, "references": refs}


if __name__ == "__main__":
    console()
