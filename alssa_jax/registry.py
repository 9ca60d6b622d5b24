"""Every name list of alssa_jax in one place: the bottom of the import graph (imports nothing).

Pluggable parts are registered here by name -> "module" (imported by name when an engine is
built: `plant.load_dynamics`, `rollout.load_executor`), so that adding a dynamics backend or an
executor is one new module and one line below, and the config can check a name without importing
JAX. The interfaces:

- a dynamics backend module defines `make_dynamics(mj_model) -> types.DynamicsBackend`
  (`dynamics(q, qvel) -> Dynamics`, `solve(mass, rhs)`; see mjx_dynamics.py, chain.py);
- an executor module defines `make_metrics_fn(plant, controller, task, cfg, *, mesh=None)`
  returning fn(gains (B,), scenarios (B,)) -> Metrics (B,) (see closed_loop.py, fused_rollout.py).
"""

# Dynamics backends: M(q) and C(q, qdot) qdot + G(q) from the MjModel.
DYNAMICS = {
    "mjx": "alssa_jax.mjx_dynamics",
    "chain": "alssa_jax.chain",
}

# Executors: how a batch of rollouts is run.
EXECUTORS = {
    "scan": "alssa_jax.closed_loop",
    "kernel": "alssa_jax.fused_rollout",
    "native": "alssa_jax.native_rollout",
}

# Controllers and the names of their gains, in the order of a gain vector.
CONTROLLER_GAINS = {
    "alssa_rbftsm": ("alpha", "beta", "k1", "k2", "k3", "k4"),
    "rbf_fntsm": ("alpha", "beta", "k1", "k2", "k3", "k4"),
    "gftsm": ("alpha", "beta", "phi", "gamma"),
}
CONTROLLER_NAMES = tuple(CONTROLLER_GAINS)

# Optimisers (init / ask / tell strategies).
OPTIMIZER_NAMES = ("alssa", "ssa", "random_search", "alssa_corrected", "cma_es", "pso", "de",
                   "de_separable")
# The smallest population each optimiser works with (evosax's CMA-ES needs 2 samples, DE 4: a
# target and three others); the rest work with one candidate.
MIN_POPULATION = {"cma_es": 2, "pso": 1, "de": 4, "de_separable": 4}
# ALSSA's hyperparameters (eq. 29 inertia weight, eq. 33 leader count): the one source of defaults.
ALSSA_DEFAULTS = {"w_max": 0.9, "w_min": 0.4, "b0": 0.75, "k0": 0.2}

# sim.kernel_lanes: GPU threads per rollout in the one-kernel executor (1: a rollout a thread;
# 8: a joint a thread, fused_rollout.py).
KERNEL_LANES = (1, 8)

# sim.kernel_math: how the one-kernel executor evaluates float32 exp, log, tanh, sin, cos and
# divisions (kernel_math.py): "fast" (the GPU's hardware approximations) or "accurate" (libdevice).
KERNEL_MATH = ("fast", "accurate")

# search.refine_checkpoint: what reverse mode through the metrics scan stores
# (closed_loop.scan_steps).
CHECKPOINTS = ("none", "step", "nested")

# search.refine_mode: how the refinement differentiates the rollout (refine.py). "forward": one
# tangent per gain (D of them, vmapped), no tape; "reverse": one backward pass over the stored
# (or, with refine_checkpoint, recomputed) steps.
REFINE_MODES = ("forward", "reverse")

INTEGRATORS = ("euler", "rk4")
PRECISIONS = ("float64", "float32")
