"""Executor "kernel": the whole metrics rollout as one GPU kernel (`sim.executor = "kernel"`).

On a GPU the `lax.scan` rollout is latency-bound: every 1 ms step is a few kernel launches, and
the paper's search is 5e6 steps one after another. Here one Pallas (Triton) kernel runs the entire
horizon: each GPU thread owns one rollout (or one joint of it, below) and keeps its state (q, qdot, the 13 x 6 RBF weights,
the metric sums) in registers for all K steps, so a batch of rollouts is a single launch.

The kernel body is `closed_loop.metrics_step`, the very step the scan executor runs, applied to
the per-joint layout (`joints.PerJoint`: every joint quantity one (block,) vector, because Triton
tensors must have power-of-two shapes and a joint axis of 6 has none); the controller laws,
friction, disturbance, the integrators and the metric sums are the shared definitions, and the
dynamics backend must take that layout (`chain`). What is written here is only the packing of a
batch into tiles, the time loop, and the launch. Results match the scan rollout
to rounding (asserted in tests/test_fused.py).

Two variants, by `sim.kernel_lanes` (registry.KERNEL_LANES):
- 1 (default): one GPU thread per rollout, every joint quantity a (block,) vector (`PerJoint`);
- 8: one thread per joint of a rollout (`joints.Lanes`: each joint vector one (block, 8) tile,
  joint j in lane j, lanes 6-7 padding; per-rollout values (block, 1) columns). The controller,
  RBF net, friction, integrator and metric sums run across the lanes, the RBF weights are 13
  (block, 8) tiles (13 values a thread instead of 78); the 6x6 products, the RBF distances and
  the divergence test are masked reductions over the lanes; the chain dynamics and the LDL^T
  solve stay scalar on (block, 1) columns, which Triton replicates over a rollout's lanes.
  Same `metrics_step`, same laws, another layout.

Off a GPU the kernel runs in Pallas' interpreter (for tests; use the scan for speed on a CPU).

Public API
----------
make_metrics_fn(plant, controller, task, cfg, *, mesh=None)   (gains (B,), scenarios (B,)) -> Metrics (B,)
lower_for_gpu(engine, controller, batch)        the kernel rollout lowered for CUDA, on any host
per_joint_metrics(plant, controller, task, gains, scenario)   the kernel's body, as plain JAX
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from ._platform import abstract_gpu, trace_platform
from .closed_loop import finish, initial_state, metrics_step, zero_sums
from .config import ConfigError
from .controllers import Controller
from .joints import LANE_WIDTH, Lanes, PerJoint
from .kernel_math import kernel_body
from .plant import Plant, complete_scenario
from .types import NUM_JOINTS as N, Metrics, Scenario, Task

BLOCK = 32          # rollouts per kernel instance: one warp, one rollout per thread
IN_ROWS = 32        # packed inputs: gains (<= 6), q0 (6), qdot0 (6), then SCALAR_FIELDS (6)
# The Scenario's per-rollout scalars, one packed row each, in this order.
SCALAR_FIELDS = ("disturbance_amplitude", "model_scale", "disturbance_frequency",
                 "viscous_friction", "coulomb_friction", "payload_mass")
OUT_ROWS = 32       # packed outputs: J, steady mean (6), steady max (6), variation (6), peak (6), diverged

# The multi-lane kernel (kernel_lanes = 8): rollouts are rows, joints lanes.
LANE_BLOCK = 4      # rollouts per kernel instance: 4 x 8 lanes = one warp, one joint per thread
LANE_IN = 4 * LANE_WIDTH    # packed columns: gains (<= 6) at 0, q0 at 8, qdot0 at 16, SCALAR_FIELDS at 24
LANE_OUT = 8 * LANE_WIDTH   # J at 0, diverged at 1; steady mean, steady max, variation, peak at 8, 16, 24, 32
GAIN_ROWS = 8       # packed inputs with a fixed scenario: the gains only (<= 6), padded
TAKES_FIXED_SCENARIO = True   # make_metrics_fn(..., fixed_scenario=): the scenario baked in as constants
TAKES_FIELDS = True           # make_metrics_fn(..., fields=): only those metrics computed (the rest NaN)


def per_joint_metrics(plant: Plant, controller: Controller, task: Task, gains,
                      scenario: Scenario) -> Metrics:
    """The metrics rollout on per-joint vectors: closed_loop.metrics_step in a fori_loop.

    gains: controller.gains_type of (block,) arrays; scenario: PerJoint (block,) initial state,
    (block,) scalars (disturbance, model scale, friction, payload; None: nominal). Returns Metrics
    whose (6,) fields are PerJoint. The same in the lane layout: (block, 1) gains and scalars,
    Lanes initial state and (6,) fields. This is the body of both kernels, and runs as plain JAX.
    """
    step = functools.partial(metrics_step, plant, controller, task, gains, scenario)
    carry = (initial_state(controller, scenario), zero_sums(scenario.initial_position))
    u = max(1, min(task.unroll, task.num_steps))   # sim.unroll steps a loop iteration (Pallas'
    loops = task.num_steps // u                    # Triton lowering has no scan unroll)

    def body(i, c):
        for j in range(u):
            c = step(c, i * u + j)
        return c

    carry = jax.lax.fori_loop(0, loops, body, carry)
    for k in range(loops * u, task.num_steps):     # the remainder, < u steps
        carry = step(carry, jnp.int32(k))
    state, sums = carry
    return finish(sums, state.diverged, task.num_steps, task.steady_start)


def _column(x, i: int, axis: int):
    """Index i of x along `axis`, the axis kept at size 1: a masked sum, exact (one nonzero term)."""
    index = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis)
    return jnp.sum(jnp.where(index == i, x, jnp.zeros_like(x)), axis=axis, keepdims=True)


def _place(out, value, i: int, axis: int):
    """out with index i along `axis` set to value (size 1 on that axis), as a select."""
    index = jax.lax.broadcasted_iota(jnp.int32, out.shape, axis)
    return jnp.where(index == i, jnp.broadcast_to(value, out.shape), out)


# Triton's coalescing pass walks the whole kernel once per memory operation, and a Pallas store is
# a load and a store, so the kernels' field-by-field reads and writes (88 memory operations for
# kernel_lanes = 1, 26 for 8) made that pass nearly all of the Triton compile. The outputs are now
# put together in registers (selects, once a kernel) and written by one whole-block store; the
# lane kernel reads its inputs as four (LANE_BLOCK, 8) tiles. The inputs of kernel_lanes = 1 stay
# one (BLOCK,) row a load: a whole-block load would be coalesced into a layout of four rollouts a
# thread, which Triton then carries into the time loop (9x the instructions, measured). Counts and
# seconds: benchmarks/results/kernel-sass-blockio-cpu.json.

def _fixed_scenario(fixed, joint, scalar):
    """The fixed scenario (numpy values, completed) in a kernel's layout, as constants:
    joint(values (6,)) builds a joint vector, scalar(value) a per-rollout value."""
    return Scenario(joint(fixed.initial_position), joint(fixed.initial_velocity),
                    **{f: scalar(float(getattr(fixed, f))) for f in SCALAR_FIELDS})


def _body_metrics(plant, controller, task, gains, scenario, math, fields=None):
    """per_joint_metrics, its float32 elementary functions evaluated as math = (sim.kernel_math,
    native) says (kernel_math.kernel_body); the fields not in `fields` (None: all) NaN, so that
    Triton drops their running sums from the time loop (objective and diverged are always kept)."""
    body = lambda g, s: per_joint_metrics(plant, controller, task, g, s)
    m = kernel_body(body, math[0], native=math[1])(gains, scenario)
    if fields is None:
        return m
    nan = lambda x: jnp.full_like(x, jnp.nan)
    return m._replace(**{f: jax.tree_util.tree_map(nan, getattr(m, f)) for f in m._fields
                         if f not in fields and f not in ("objective", "diverged")})


def _kernel(in_ref, out_ref, *, plant: Plant, controller: Controller, task: Task, fixed=None,
            math=("accurate", False), fields=None):
    """One block of rollouts, the whole horizon (per_joint_metrics on the block's tile)."""
    row = lambda i: in_ref[i, :]
    num_gains = len(controller.gain_names)
    gains = controller.gains_type(*(row(i) for i in range(num_gains)))
    o = num_gains
    if fixed is None:
        scenario = Scenario(PerJoint(row(o + i) for i in range(N)),
                            PerJoint(row(o + N + i) for i in range(N)),
                            **{f: row(o + 2 * N + j) for j, f in enumerate(SCALAR_FIELDS)})
    else:
        const = lambda v: jnp.full(in_ref.shape[1:], v, in_ref.dtype)
        scenario = _fixed_scenario(fixed, lambda v6: PerJoint(const(float(v)) for v in v6), const)
    m = _body_metrics(plant, controller, task, gains, scenario, math, fields)
    outputs = ([m.objective, *m.steady_mean_error, *m.steady_max_error, *m.torque_variation,
                *m.peak_torque, jnp.where(m.diverged, 1.0, 0.0).astype(m.objective.dtype)])
    out = jnp.zeros(out_ref.shape, m.objective.dtype)
    for i, x in enumerate(outputs):
        out = _place(out, x[None, :], i, 0)
    out_ref[...] = out


def _lanes_kernel(in_ref, out_ref, *, plant: Plant, controller: Controller, task: Task,
                  fixed=None, math=("accurate", False), fields=None):
    """One block of LANE_BLOCK rollouts (rows), the whole horizon, joints across the lanes."""
    w = LANE_WIDTH
    rows = out_ref.shape[0]
    tiles = [in_ref[:, k * w:(k + 1) * w] for k in range(in_ref.shape[1] // w)]   # (rows, w) each
    gains = controller.gains_type(*(_column(tiles[0], i, 1) for i in range(len(controller.gain_names))))
    if fixed is None:
        scenario = Scenario(Lanes(tiles[1]), Lanes(tiles[2]),
                            **{f: _column(tiles[3], j, 1) for j, f in enumerate(SCALAR_FIELDS)})
    else:
        def joint(v6):                    # joint j's value in lane j, 0 in the padding lanes
            tile = jnp.zeros((rows, w), in_ref.dtype)
            for j, v in enumerate(v6):
                tile = _place(tile, jnp.asarray(float(v), in_ref.dtype), j, 1)
            return Lanes(tile)
        scenario = _fixed_scenario(fixed, joint,
                                   lambda v: jnp.full((rows, 1), v, in_ref.dtype))
    m = _body_metrics(plant, controller, task, gains, scenario, math, fields)
    out = jnp.zeros((rows, LANE_OUT // w, w), m.objective.dtype)
    head = _place(_place(jnp.zeros((rows, w), out.dtype), m.objective, 0, 1),
                  jnp.where(m.diverged, 1.0, 0.0).astype(out.dtype), 1, 1)
    fields = (m.steady_mean_error, m.steady_max_error, m.torque_variation, m.peak_torque)
    for k, x in enumerate((head, *(f.value for f in fields))):
        out = _place(out, x[:, None, :], k, 1)
    out_ref[...] = out.reshape(rows, LANE_OUT)


def _compiler_params():
    return pl_triton.CompilerParams(num_warps=1, num_stages=1)


def _rows_packing(gains, scenarios):
    """kernel_lanes = 1: fields are rows, rollouts columns (coalesced per-field loads); with no
    scenarios (a fixed one) the gains only."""
    batch, dtype = gains[0].shape[0], gains[0].dtype
    rows = list(gains)
    if scenarios is not None:
        rows += ([scenarios.initial_position[:, i] for i in range(N)]
                 + [scenarios.initial_velocity[:, i] for i in range(N)]
                 + [getattr(scenarios, f) for f in SCALAR_FIELDS])
    rows = [jnp.broadcast_to(jnp.asarray(r, dtype), (batch,)) for r in rows]
    height = IN_ROWS if scenarios is not None else GAIN_ROWS
    packed = jnp.stack(rows + [jnp.zeros_like(rows[0])] * (height - len(rows)))

    def unpack(out):
        cols = lambda lo: out[lo:lo + N].T
        return Metrics(out[0], cols(1), cols(1 + N), cols(1 + 2 * N), cols(1 + 3 * N),
                       out[1 + 4 * N] > 0.5)
    return packed, unpack


def _lanes_packing(gains, scenarios):
    """kernel_lanes = 8: rollouts are rows; fields columns in groups of LANE_WIDTH; with no
    scenarios (a fixed one) the gains' group only."""
    batch, dtype = gains[0].shape[0], gains[0].dtype
    zero = jnp.zeros((batch,), dtype)
    w = LANE_WIDTH
    cols = [zero] * (LANE_IN if scenarios is not None else w)
    for i, g in enumerate(gains):
        cols[i] = g
    if scenarios is not None:
        for j in range(N):
            cols[w + j] = scenarios.initial_position[:, j]
            cols[2 * w + j] = scenarios.initial_velocity[:, j]
        for j, f in enumerate(SCALAR_FIELDS):
            cols[3 * w + j] = getattr(scenarios, f)
    cols = [jnp.broadcast_to(jnp.asarray(c, dtype), (batch,)) for c in cols]
    packed = jnp.stack(cols, axis=1)

    def unpack(out):
        field = lambda i: out[:, i * w:i * w + N]
        return Metrics(out[:, 0], field(1), field(2), field(3), field(4), out[:, 1] > 0.5)
    return packed, unpack


def make_metrics_fn(plant: Plant, controller: Controller, task: Task, cfg=None, *, mesh=None,
                    interpret: bool | None = None, fixed_scenario: Scenario | None = None,
                    fields: tuple[str, ...] | None = None):
    """The batched metrics rollout of `controller` as one kernel launch.

    Returns fn(gains, scenarios) -> Metrics, with a gains pytree of (B,) leaves and a batched
    Scenario (B,), like `jax.vmap(closed_loop.rollout_metrics)`. mesh: a 1-D device mesh (axis
    "batch") to shard the batch over, fixed here so that it is part of what a jit of fn caches
    (None: one device). interpret: run Pallas' interpreter (default: whenever the platform
    traced for, _platform.trace_platform, is not a GPU). cfg.sim.kernel_lanes picks the variant
    (1 or 8; None cfg: 1).
    fixed_scenario: one rollout's Scenario of concrete values, the same for every rollout (a
    nominal search), baked into the kernel as constants: fn(gains, None). It reads only the
    gains then (6 or 1 memory operations instead of 24 or 4: a shorter Triton compile).
    fields: the Metrics fields the caller reads (None: all); the others come back NaN, and their
    running sums are not computed (a search that reads J and the peak torque: about 50 fewer
    instructions a step). objective and diverged are always computed.
    cfg.sim.kernel_math: how float32 exp, log, tanh, sin, cos and divisions are evaluated
    (kernel_math.py; on the GPU the hardware approximations, in the interpreter their emulation;
    None cfg: "accurate").
    """
    fields = None if fields is None else tuple(fields)
    unknown = sorted(set(fields or ()) - set(Metrics._fields))
    if unknown:
        raise ValueError(f"fused_rollout: unknown metrics fields {', '.join(unknown)}; allowed "
                         f"{', '.join(Metrics._fields)}")
    if not plant.backend.per_joint:
        raise ConfigError(f"sim.executor = 'kernel' needs a dynamics backend with the per-joint "
                          f"layout (chain); sim.backend is {plant.backend.name!r}")
    lanes = 1 if cfg is None else cfg.sim.kernel_lanes     # checked by SimConfig
    if interpret is None:
        interpret = trace_platform() != "gpu"
    math = ("accurate" if cfg is None else cfg.sim.kernel_math, not interpret)
    fixed = None
    if fixed_scenario is not None:
        fixed = complete_scenario(plant, jax.tree_util.tree_map(np.asarray, fixed_scenario))
    if lanes == 1:      # axis: the batch axis of the packed tiles
        body, pack, axis = _kernel, _rows_packing, 1
        in_block, out_block = (IN_ROWS if fixed is None else GAIN_ROWS, BLOCK), (OUT_ROWS, BLOCK)
    else:
        body, pack, axis = _lanes_kernel, _lanes_packing, 0
        in_block = (LANE_BLOCK, LANE_IN if fixed is None else LANE_WIDTH)
        out_block = (LANE_BLOCK, LANE_OUT)
    block, out_w = in_block[axis], out_block[1 - axis]
    index = (lambda b: (0, b)) if axis == 1 else (lambda b: (b, 0))

    def call(packed):
        kernel = functools.partial(body, plant=plant, controller=controller, task=task,
                                   fixed=fixed, math=math, fields=fields)
        width = packed.shape[axis]
        out_shape = (out_w, width) if axis == 1 else (width, out_w)
        with warnings.catch_warnings():   # JAX 0.11 warns at every Triton lowering
            warnings.filterwarnings("ignore", message="The Pallas Triton backend is deprecated",
                                    category=DeprecationWarning)
            return pl.pallas_call(
                kernel, out_shape=jax.ShapeDtypeStruct(out_shape, packed.dtype),
                grid=(width // block,),
                in_specs=[pl.BlockSpec(in_block, index)],
                out_specs=pl.BlockSpec(out_block, index),
                interpret=interpret, compiler_params=None if interpret else _compiler_params(),
                name=f"fused_rollout_{controller.name}" + ("" if lanes == 1 else f"_lanes{lanes}"))(packed)

    def fn(gains, scenarios) -> Metrics:
        if (scenarios is None) != (fixed is not None):
            raise ValueError("fused_rollout: pass scenarios=None exactly when the kernel was built "
                             "with a fixed_scenario")
        leaves = list(gains)
        batch = leaves[0].shape[0]
        packed, unpack = pack(leaves, None if fixed is not None
                              else complete_scenario(plant, scenarios))
        per_call = block * (1 if mesh is None else mesh.size)
        width = -(-batch // per_call) * per_call
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, width - batch)
        packed = jnp.pad(packed, pad, mode="edge")   # pad with real rollouts
        if mesh is None:
            out = call(packed)
        else:
            spec = (jax.sharding.PartitionSpec(None, "batch") if axis == 1
                    else jax.sharding.PartitionSpec("batch", None))
            out = jax.shard_map(call, mesh=mesh, in_specs=spec, out_specs=spec,
                                check_vma=False)(packed)
        return unpack(out[:, :batch] if axis == 1 else out[:batch])

    return fn


def lower_for_gpu(engine, controller: str, batch: int = BLOCK, *, fixed_scenario: bool = False,
                  fields: tuple[str, ...] | None = None):
    """The kernel rollout of `controller` (unit gains, default scenario) lowered for CUDA.

    Works on a host without a GPU: what a GPU build would compile (jax.stages.Lowered).
    fixed_scenario: bake the config's scenario in (make_metrics_fn's fixed_scenario); fields:
    make_metrics_fn's (a search's: objective.metric_fields).
    """
    with engine.precision(), abstract_gpu():
        fixed = engine.scenario() if fixed_scenario else None
        fn = make_metrics_fn(engine.plant, engine.controllers[controller], engine.task, engine.cfg,
                             interpret=False, fixed_scenario=fixed, fields=fields)
        gains = engine.gains(controller, jnp.ones((batch, len(engine.controllers[controller].gain_names))))
        scenarios = None if fixed_scenario else jax.tree_util.tree_map(
            lambda x: jnp.broadcast_to(x, (batch, *x.shape)), engine.scenario())
        return jax.jit(fn).trace(gains, scenarios).lower(lowering_platforms=("cuda",))


__all__ = ["make_metrics_fn", "lower_for_gpu", "per_joint_metrics", "BLOCK", "LANE_BLOCK",
           "TAKES_FIXED_SCENARIO", "TAKES_FIELDS"]
