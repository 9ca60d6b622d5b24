"""The small public API: `simulate` and `evaluate` on a config file or Config."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from .config import Config, load_config
from .rollout import Metrics, Trajectory, get_engine


def _config(config: Config | str | Path) -> Config:
    return config if isinstance(config, Config) else load_config(config)


def simulate(config: Config | str | Path, controller: str, params=None) -> Trajectory:
    """One rollout of `controller` with `params` (dict or D-vector; None: the config's gains).

    Returns a Trajectory of numpy arrays: t (K,), q, qvel, q_ref, qvel_ref, tau, e, s (K, 6).
    """
    engine = get_engine(_config(config))
    traj = engine.trajectory(controller, params)
    return Trajectory(*(np.asarray(x) for x in jax.device_get(traj)))


def evaluate(config: Config | str | Path, controller: str, params_batch, scenarios=None) -> Metrics:
    """Metrics for a batch of gains in one vmapped, compiled call (numpy results).

    params_batch: a (B, D) array in the controller's gain order, or a gains NamedTuple/dict of
    (B,) arrays. A second call with the same batch shape does not recompile.
    """
    engine = get_engine(_config(config))
    out = engine.evaluate(controller, params_batch, scenarios)
    return Metrics(*(np.asarray(x) for x in jax.device_get(out)))
