"""The small public API: `simulate` and `evaluate` on a config file or Config.

Every argument is checked here, at the boundary: a wrong controller name, a gain name that is
missing, unknown or misspelled, a gain array of the wrong shape or a gain that is NaN or infinite
raises one ValueError (or a TypeError for a wrong type) that names what is allowed, before anything is compiled.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from .arguments import batch_gains, check_scenarios, controller_names, single_gains
from .config import Config, load_config
from .rollout import Metrics, Trajectory, get_engine


def _config(config: Config | str | Path, where: str) -> Config:
    if isinstance(config, Config):
        return config
    if isinstance(config, (str, os.PathLike)):
        return load_config(config)
    raise TypeError(f"{where}: config must be a Config or the path of a TOML file, "
                    f"got {type(config).__name__}")


def simulate(config: Config | str | Path, controller: str, params=None) -> Trajectory:
    """One rollout of `controller` with `params` (dict name -> value or a (D,) vector in gain
    order; None: the config's gains).

    Returns a Trajectory of numpy arrays: t (K,), q, qvel, q_ref, qvel_ref, tau, e, s (K, 6).
    """
    name, names = controller_names(controller, "simulate")
    gains = single_gains(params, name, names)
    engine = get_engine(_config(config, "simulate"))
    traj = engine.trajectory(name, gains)
    return Trajectory(*(np.asarray(x) for x in jax.device_get(traj)))


def evaluate(config: Config | str | Path, controller: str, params_batch, scenarios=None) -> Metrics:
    """Metrics for a batch of gains in one vmapped, compiled call (numpy results).

    params_batch: a (B, D) array in the controller's gain order, or a dict / gains NamedTuple of
    (B,) arrays. scenarios: None or a Scenario batched over the same B. A second call with the
    same batch shape does not recompile.
    """
    name, names = controller_names(controller, "evaluate")
    batch = batch_gains(params_batch, name, names)
    check_scenarios(scenarios, batch.shape[0])
    engine = get_engine(_config(config, "evaluate"))
    out = engine.evaluate(name, batch, scenarios)
    return Metrics(*(np.asarray(x) for x in jax.device_get(out)))
