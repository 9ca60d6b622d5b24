"""alssa_jax: JAX/MJX tuning engine for robot-arm sliding-mode controllers (ALSSA-RBFTSM).

Importing alssa_jax sets the XLA:CPU fast-math flags before JAX initialises (see `_platform`).
"""

from ._platform import set_xla_flags as _set_xla_flags

_set_xla_flags()

from .api import evaluate, simulate  # noqa: E402
from .config import Config, ConfigError, load_config  # noqa: E402
from .controllers import (  # noqa: E402
    CONTROLLERS, Controller, GFTSMGains, Observation, RBFState, TSMGains, make_controller,
    rbf_features, rbf_update,
)
from .optimizer import (  # noqa: E402
    ALSSA, ALSSA_CORRECTED, RANDOM_SEARCH, SSA, STRATEGIES, ALSSAParams, SSAParams, Strategy,
    get_strategy, make_minimize, minimize,
)
from .rollout import Engine, Metrics, Scenario, Trajectory, get_engine  # noqa: E402
from .search import SearchResult, run_search  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "ALSSA", "ALSSA_CORRECTED", "ALSSAParams", "RANDOM_SEARCH", "SSA", "SSAParams", "STRATEGIES",
    "SearchResult", "Strategy", "get_strategy", "make_minimize", "minimize", "run_search",
    "CONTROLLERS", "Config", "ConfigError", "Controller", "Engine", "GFTSMGains", "Metrics",
    "Observation", "RBFState", "Scenario", "TSMGains", "Trajectory", "evaluate", "get_engine",
    "load_config", "make_controller", "rbf_features", "rbf_update", "simulate",
]
