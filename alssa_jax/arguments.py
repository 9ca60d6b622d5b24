"""Checks of the arguments the public API takes (gains, scenarios, controller names), at the
boundary: one ValueError (or a TypeError for a wrong type) naming the argument and what is
allowed, before anything is compiled. Used by `api` (simulate, evaluate) and `rollout.Engine`
(evaluate, trajectory). numpy only.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping

import numpy as np

from .registry import CONTROLLER_GAINS, CONTROLLER_NAMES
from .types import Scenario


def controller_names(name, where: str) -> tuple[str, tuple[str, ...]]:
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


def single_gains(params, controller: str, names: tuple[str, ...], where: str = "simulate") -> dict | None:
    """One rollout's params (a dict name -> value, a gains NamedTuple or a (D,) vector in gain
    order) as a dict name -> float, or None (None: the config's gains)."""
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


def batch_gains(params_batch, controller: str, names: tuple[str, ...], where: str = "evaluate") -> np.ndarray:
    """A batch of params (a (B, D) array, or a dict / gains NamedTuple of (B,) arrays) as a
    (B, D) float array in gain order."""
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


def check_scenario_type(scenario, where: str, what: str, kind: str = "a Scenario (alssa_jax.Scenario)") -> None:
    """TypeError unless scenario is None or a Scenario."""
    if scenario is not None and not isinstance(scenario, Scenario):
        raise TypeError(f"{where}: {what} must be {kind} or None, got {type(scenario).__name__}")


def check_scenarios(scenarios, batch: int) -> None:
    """evaluate's scenarios: None, or a Scenario batched over the B gain rows."""
    check_scenario_type(scenarios, "evaluate", "scenarios", "a batched Scenario")
    if scenarios is None:
        return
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
