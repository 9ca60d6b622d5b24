"""The small public API: `simulate` and `evaluate` on a config file or Config.

Every argument is checked here, at the boundary: a wrong controller name, a gain name that is
missing, unknown or misspelled, a gain array of the wrong shape or a gain that is NaN or infinite
raises one ValueError (or a TypeError for a wrong type) that names what is allowed, before anything is compiled.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np

from .config import Config, load_config
from .registry import CONTROLLER_GAINS, CONTROLLER_NAMES
from .rollout import Metrics, Scenario, Trajectory, get_engine


def _config(config: Config | str | Path, where: str) -> Config:
    if isinstance(config, Config):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    raise TypeError(f"{where}: config must be a Config or the path of a TOML file, "
                    f"got {type(config).__name__}")


def _controller(name, where: str) -> tuple[str, tuple[str, ...]]:
    """(name, its gain names); ValueError listing registry.CONTROLLER_NAMES for an unknown one."""
    if not isinstance(name, str):
        raise TypeError(f"{where}: controller must be a name ({', '.join(CONTROLLER_NAMES)}), "
                        f"got {type(name).__name__}")
    if name not in CONTROLLER_GAINS:
        raise ValueError(f"{where}: unknown controller {name!r}; allowed: {', '.join(CONTROLLER_NAMES)}")
    return name, CONTROLLER_GAINS[name]


def _check_names(given, names: tuple[str, ...], controller: str, where: str) -> None:
    """The gain names must be exactly the controller's: say which are missing or unknown."""
    given = list(given)
    unknown = [k for k in given if k not in names]
    missing = [k for k in names if k not in given]
    if not unknown and not missing:
        return
    parts = []
    if missing:
        parts.append("missing " + ", ".join(missing))
    for k in unknown:
        close = difflib.get_close_matches(str(k), missing or names, n=1, cutoff=0.5)
        parts.append(f"unknown {k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    raise ValueError(f"{where}: {controller} takes the gains {', '.join(names)}; " + "; ".join(parts))


def _numeric(value, what: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{where}: {what} must be real numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{where}: {what} must be finite, got {arr.tolist()!r}")
    return arr


def _as_mapping(params):
    """A gains NamedTuple (TSMGains, GFTSMGains) as a dict; anything else unchanged."""
    return params._asdict() if isinstance(params, tuple) and hasattr(params, "_asdict") else params


def _single_gains(params, controller: str, names: tuple[str, ...]) -> dict | None:
    """simulate's params as a dict name -> float (or None: the config's gains)."""
    where = "simulate"
    if params is None:
        return None
    params = _as_mapping(params)
    if isinstance(params, Mapping):
        _check_names(params, names, controller, where)
        out = {}
        for k in names:
            v = _numeric(params[k], f"gain {k!r}", where)
            if v.shape != ():
                raise ValueError(f"{where}: gain {k!r} must be one number, got shape {v.shape}")
            out[k] = float(v)
        return out
    vec = _numeric(params, "params", where)
    if vec.shape != (len(names),):
        raise ValueError(f"{where}: params for {controller} must be a dict of {', '.join(names)} "
                         f"or a vector of shape ({len(names)},), got shape {vec.shape}")
    return dict(zip(names, map(float, vec)))


def _batch_gains(params_batch, controller: str, names: tuple[str, ...]) -> np.ndarray:
    """evaluate's params_batch as a (B, D) float array in gain order."""
    where = "evaluate"
    d = len(names)
    params_batch = _as_mapping(params_batch)
    if isinstance(params_batch, Mapping):
        _check_names(params_batch, names, controller, where)
        cols = [_numeric(params_batch[k], f"gain {k!r}", where) for k in names]
        shapes = {c.shape for c in cols}
        if len(shapes) != 1 or len(next(iter(shapes))) != 1:
            raise ValueError(f"{where}: each gain of {controller} must be a (B,) array, all of one "
                             f"B; got shapes {', '.join(f'{k}: {c.shape}' for k, c in zip(names, cols))}")
        batch = np.stack(cols, axis=-1)
    else:
        batch = _numeric(params_batch, "params_batch", where)
    if batch.ndim != 2 or batch.shape[1] != d or batch.shape[0] < 1:
        raise ValueError(f"{where}: params_batch for {controller} must have shape (B, {d}) with "
                         f"columns {', '.join(names)} and B >= 1, got shape {batch.shape}")
    return batch


def _check_scenarios(scenarios, batch: int) -> None:
    if scenarios is None:
        return
    if not isinstance(scenarios, Scenario):
        raise TypeError(f"evaluate: scenarios must be a batched Scenario or None, got "
                        f"{type(scenarios).__name__}")
    want = {"initial_position": (batch, 6), "initial_velocity": (batch, 6),
            "disturbance_amplitude": (batch,), "model_scale": (batch,)}
    for field, shape in want.items():
        got = np.shape(getattr(scenarios, field))
        if tuple(got) != shape:
            raise ValueError(f"evaluate: scenarios.{field} must have shape {shape} for B = {batch} "
                             f"gain rows, got {tuple(got)}")
    for field in Scenario._fields[len(want):]:      # optional: None (nominal), () or (B,)
        value = getattr(scenarios, field)
        if value is not None and tuple(np.shape(value)) not in ((), (batch,)):
            raise ValueError(f"evaluate: scenarios.{field} must be None, a scalar or shape "
                             f"({batch},) for B = {batch} gain rows, got {tuple(np.shape(value))}")


def simulate(config: Config | str | Path, controller: str, params=None) -> Trajectory:
    """One rollout of `controller` with `params` (dict name -> value or a (D,) vector in gain
    order; None: the config's gains).

    Returns a Trajectory of numpy arrays: t (K,), q, qvel, q_ref, qvel_ref, tau, e, s (K, 6).
    """
    name, names = _controller(controller, "simulate")
    gains = _single_gains(params, name, names)
    engine = get_engine(_config(config, "simulate"))
    traj = engine.trajectory(name, gains)
    return Trajectory(*(np.asarray(x) for x in jax.device_get(traj)))


def evaluate(config: Config | str | Path, controller: str, params_batch, scenarios=None) -> Metrics:
    """Metrics for a batch of gains in one vmapped, compiled call (numpy results).

    params_batch: a (B, D) array in the controller's gain order, or a dict / gains NamedTuple of
    (B,) arrays. scenarios: None or a Scenario batched over the same B. A second call with the
    same batch shape does not recompile.
    """
    name, names = _controller(controller, "evaluate")
    batch = _batch_gains(params_batch, name, names)
    _check_scenarios(scenarios, batch.shape[0])
    engine = get_engine(_config(config, "evaluate"))
    out = engine.evaluate(name, batch, scenarios)
    return Metrics(*(np.asarray(x) for x in jax.device_get(out)))
