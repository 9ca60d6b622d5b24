"""TOML configuration, validated into frozen, hashable dataclasses.

Every convention that SPEC.md fixes is a field here with SPEC's default; every name list and the
ALSSA defaults come from `registry.py`. A config file only lists what it changes. Each section is
checked when it is constructed (`__post_init__`), from TOML or in code, so an invalid `Config`
cannot exist; errors name the key and what is allowed, in one line (`ConfigError`). Equality and
hashing ignore `Config.source` (where it was read from), so one content is one engine-cache key.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .registry import (ALSSA_DEFAULTS, CHECKPOINTS, CONTROLLER_GAINS, CONTROLLER_NAMES, DYNAMICS,
                       EXECUTORS, INTEGRATORS, KERNEL_LANES, KERNEL_MATH, MIN_POPULATION, OPTIMIZER_NAMES,
                       PRECISIONS, REFINE_MODES)

AUTO = "auto"                    # sim.backend / executor / precision: this host's fastest path (auto.py)

PACKAGE_ROOT = Path(__file__).resolve().parent
DEFAULT_MODEL = PACKAGE_ROOT.parent / "assets" / "irb120.xml"
if not DEFAULT_MODEL.exists():  # installed as a wheel: the asset is shipped inside the package
    DEFAULT_MODEL = PACKAGE_ROOT / "assets" / "irb120.xml"

PAPER_RBF_CENTRES = (-1.0, -0.5, -0.25, -0.125, -0.0625, -0.03125, 0.0,
                     0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0)

# Bounds on sizes, so that a typo cannot ask for a run that can never fit or finish.
MAX_SEED = 2**31 - 1             # seeds seed .. seed + runs - 1 must fit a PRNG key's int32
MAX_POPULATION = 1_000_000
MAX_ITERATIONS = 1_000_000
MAX_RUNS = 10_000
MAX_BATCH = 1_000_000            # runs x population rollouts evaluated as one batch
MAX_STEPS = 10_000_000           # horizon / dt; a trajectory record is ~350 B a step (3.5 GB)
MIN_STEPS = 10                   # fewer leave no steady-state window worth the name
MAX_UNROLL = 64                  # lax.scan unroll: compile time grows with it
MAX_DEVICES = 4096
MAX_ARM_STEPS = 10**13           # population x iterations x runs x steps of one search
MAX_CONFIG_BYTES = 1 << 20       # a config file larger than 1 MiB is not a config
POSITIVE_GAINS = ("alpha", "beta")   # the surface's gains must be > 0; every other gain >= 0


class ConfigError(ValueError):
    """A bad configuration; the message is one line naming the key."""


class GainTable(dict):
    """An immutable, hashable dict of gain name -> value (float), in the controller's gain order.

    A dict subclass so that code taking a dict of gains takes it unchanged; every mutating method
    raises, and `table.alpha` reads like `table["alpha"]`.
    """

    def __init__(self, items: Mapping | typing.Iterable = ()):
        pairs = items.items() if isinstance(items, Mapping) else items
        super().__init__((str(k), float(v)) for k, v in pairs)

    def _frozen(self, *args, **kwargs):
        raise dataclasses.FrozenInstanceError("a GainTable is immutable; build a new config with "
                                              "dataclasses.replace")

    __setitem__ = __delitem__ = __ior__ = _frozen
    clear = pop = popitem = setdefault = update = _frozen

    def __getattr__(self, name: str) -> float:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    __setattr__ = _frozen

    def __hash__(self) -> int:
        return hash(tuple(self.items()))

    def __repr__(self) -> str:
        return "GainTable(" + ", ".join(f"{k}={v!r}" for k, v in self.items()) + ")"

    def __reduce__(self):
        return (GainTable, (tuple(self.items()),))

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def _hints(cls: type) -> dict:
    return typing.get_type_hints(cls)


def _coerce(key: str, value: Any, tp: Any, default: Any) -> Any:
    """Check one value against its field's type; return it in the field's type."""
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        try:
            value = float(value)
        except OverflowError:
            raise ConfigError(f"{key}: expected a finite number, got {value!r}") from None
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if tp is GainTable:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        return value
    # tuple[...]
    inner = typing.get_args(tp)[0]
    if inner is float and isinstance(value, (int, float)) and not isinstance(value, bool) \
            and isinstance(default, tuple) and default:
        value = [value] * len(default)   # a scalar broadcasts to every joint / variable
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{key}: expected a list, got {value!r}")
    return tuple(_coerce(f"{key}[{i}]", v, inner, None) for i, v in enumerate(value))


def _coerce_fields(section: str, obj: Any) -> None:
    """Type-check and normalise (lists -> tuples, ints -> floats) every field of a frozen section."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        if not f.init:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        value = _coerce(f"{section}.{f.name}", getattr(obj, f.name), hints[f.name], default)
        object.__setattr__(obj, f.name, value)


def _positive(key: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"{key}: must be > 0, got {value!r}")


def _non_negative(key: str, value: float) -> None:
    if not value >= 0:
        raise ConfigError(f"{key}: must be >= 0, got {value!r}")


def _int_range(key: str, value: int, lo: int, hi: int, what: str = "") -> None:
    if not lo <= value <= hi:
        raise ConfigError(f"{key}: must be in [{lo}, {hi}]{what}, got {value}")


def _one_of(key: str, value: str, allowed, extra: str = "") -> None:
    if value not in allowed:
        raise ConfigError(f"{key}: allowed {', '.join(repr(a) for a in allowed)}{extra}; got {value!r}")


@functools.lru_cache(maxsize=32)
def _check_model_file(path: str, mtime_ns: int, size: int) -> None:
    """plant.model must be an MJCF of a serial chain of 6 hinge joints (cached per file version)."""
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_path(path)
    except Exception as exc:   # MuJoCo raises ValueError with a multi-line XML parser message
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"plant.model: not a MuJoCo MJCF model ({path}): {first}") from None
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    types = [int(t) for t in model.jnt_type]
    if model.nq != 6 or model.nv != 6 or len(types) != 6 or any(t != hinge for t in types):
        raise ConfigError(f"plant.model: expected a serial arm of 6 hinge joints, got {len(types)} "
                          f"joints (nq={model.nq}, nv={model.nv}) in {path}")
    bodies = [int(b) for b in model.jnt_bodyid]
    for j in range(1, 6):   # each joint's body hangs below the previous joint's body
        b = bodies[j]
        while b not in (0, bodies[j - 1]):
            b = int(model.body_parentid[b])
        if b != bodies[j - 1]:
            raise ConfigError(f"plant.model: joints must form one serial chain; joint {j} is not "
                              f"below joint {j - 1} in {path}")


@dataclass(frozen=True)
class SimConfig:
    """Simulation. horizon and dt in s."""
    horizon: float = 10.0
    dt: float = 0.001
    integrator: str = "euler"          # registry.INTEGRATORS: "euler" (MuJoCo's semi-implicit) or "rk4"
    backend: str = AUTO                # registry.DYNAMICS: "mjx" (MJX smooth pipeline) or "chain"
                                       # (fused scalar dynamics); "pallas" = chain + executor kernel
    executor: str = AUTO               # registry.EXECUTORS: "scan" (lax.scan rollout), "kernel"
                                       # (one Pallas kernel, GPU) or "native" (compiled C, CPU)
    precision: str = AUTO              # registry.PRECISIONS (of the search; the final evaluation
                                       # is float64). "auto" everywhere: the fastest validated
                                       # path of this host (auto.py), resolved when an engine is built
    disable_constraints: bool = True   # contacts, joint limits and the solver off
    divergence_threshold: float = 1e3  # |q| or |qdot| beyond this (rad, rad/s) counts as diverged
    unroll: int = 1                    # time steps a loop iteration (lax.scan unroll; the kernel writes them out)
    kernel_lanes: int = 1              # registry.KERNEL_LANES: GPU threads per rollout of executor
                                       # "kernel": 1 (a rollout a thread) or 8 (a joint a thread)
    kernel_math: str = "fast"          # registry.KERNEL_MATH: the kernel's float32 exp, log, tanh,
                                       # sin, cos, division: "fast" (hardware approximations) or
                                       # "accurate" (libdevice); float64 is always accurate

    def __post_init__(self):
        _coerce_fields("sim", self)
        if self.backend == "pallas":   # the old spelling of backend = chain, executor = kernel
            object.__setattr__(self, "backend", "chain")
            object.__setattr__(self, "executor", "kernel")
        _positive("sim.horizon", self.horizon)
        _positive("sim.dt", self.dt)
        steps = self.horizon / self.dt
        if steps > MAX_STEPS:
            raise ConfigError(f"sim.horizon: {self.horizon:g} s at sim.dt = {self.dt:g} s is "
                              f"{steps:.3g} steps; at most {MAX_STEPS:.0e} are allowed")
        if self.num_steps < MIN_STEPS:
            raise ConfigError(f"sim.horizon: must cover at least {MIN_STEPS} steps of sim.dt "
                              f"({MIN_STEPS * self.dt:g} s), got {self.horizon:g} s = {self.num_steps} steps")
        _one_of("sim.integrator", self.integrator, INTEGRATORS)
        _one_of("sim.backend", self.backend, (AUTO, *DYNAMICS), " (or 'pallas' = chain + executor kernel)")
        _one_of("sim.executor", self.executor, (AUTO, *EXECUTORS))
        _one_of("sim.precision", self.precision, (AUTO, *PRECISIONS))
        _positive("sim.divergence_threshold", self.divergence_threshold)
        _int_range("sim.unroll", self.unroll, 1, MAX_UNROLL)
        _one_of("sim.kernel_lanes", self.kernel_lanes, KERNEL_LANES)
        _one_of("sim.kernel_math", self.kernel_math, KERNEL_MATH)

    @property
    def num_steps(self) -> int:
        return int(round(self.horizon / self.dt))


@dataclass(frozen=True)
class PlantConfig:
    """Plant: eq. 1 with friction F = fv qdot + fc sgn(qdot), disturbance tau_d = A sin(w t)."""
    model: str = str(DEFAULT_MODEL)            # MJCF of a serial 6-hinge arm (checked on construction)
    armature: tuple[float, ...] = (0.1,) * 6   # kg m^2 per joint (reflected motor inertia)
    viscous_friction: float = 0.1              # N m s / rad
    coulomb_friction: float = 0.1              # N m
    disturbance_amplitude: float = 0.5         # N m
    disturbance_frequency: float = 1.0         # rad/s
    model_scale: float = 0.8                   # nominal model M0 = s M, C0 qdot + G0 = s bias
    torque_limit: tuple[float, ...] = ()       # N m per joint: the drive saturates tau; () = none
    payload_position: tuple[float, ...] = (0.0, 0.0, 0.0)   # m, a payload's centre in link 6's frame

    def __post_init__(self):
        if isinstance(self.torque_limit, (int, float)) and not isinstance(self.torque_limit, bool):
            object.__setattr__(self, "torque_limit", (self.torque_limit,) * 6)   # one limit, every joint
        _coerce_fields("plant", self)
        path = Path(self.model)
        try:
            st = path.stat()
        except OSError as exc:
            raise ConfigError(f"plant.model: file not found: {self.model}"
                              + ("" if isinstance(exc, FileNotFoundError) else f" ({exc.strerror})")) from None
        if not path.is_file():
            raise ConfigError(f"plant.model: not a regular file: {self.model}")
        _check_model_file(str(path), st.st_mtime_ns, st.st_size)
        if len(self.armature) != 6 or any(a < 0 for a in self.armature):
            raise ConfigError(f"plant.armature: expected 6 values >= 0 (kg m^2), got {list(self.armature)}")
        for key in ("viscous_friction", "coulomb_friction", "disturbance_amplitude", "disturbance_frequency"):
            _non_negative(f"plant.{key}", getattr(self, key))
        _positive("plant.model_scale", self.model_scale)
        if len(self.torque_limit) not in (0, 6) or any(not x > 0 for x in self.torque_limit):
            raise ConfigError(f"plant.torque_limit: expected [] (no limit) or 6 values > 0 (N m), "
                              f"got {list(self.torque_limit)}")
        if len(self.payload_position) != 3:
            raise ConfigError(f"plant.payload_position: expected 3 values (m, link 6's frame), "
                              f"got {list(self.payload_position)}")


@dataclass(frozen=True)
class TaskConfig:
    """Reference q_d = A sin(w t) on every joint; initial state; metric window."""
    reference_amplitude: float = 0.1   # rad
    reference_frequency: float = 1.0   # rad/s
    initial_position: float = 0.05     # rad, every joint
    initial_velocity: float = 0.0      # rad/s
    steady_state_start: float = 0.5    # steady-state window starts at this fraction of the horizon

    def __post_init__(self):
        _coerce_fields("task", self)
        if not 0.0 <= self.steady_state_start < 1.0:
            raise ConfigError(f"task.steady_state_start: must be in [0, 1), got {self.steady_state_start}")
        _non_negative("task.reference_frequency", self.reference_frequency)


@dataclass(frozen=True)
class TSMConfig:
    """Fixed (untuned) constants of ALSSA-RBFTSM and RBF-FNTSM (SPEC 3)."""
    lam: float = 1.5
    a1: float = 1.2
    a2: float = 0.2
    eps_n: float = 0.1
    gamma: float = 0.01
    rbf_width: float = 10.0
    rbf_centres: tuple[float, ...] = PAPER_RBF_CENTRES
    adaptation_sign: float = -1.0   # W_dot = sign * gamma h s^T; -1 makes V_dot <= 0 for e = q - q_d

    def __post_init__(self):
        _coerce_fields("tsm", self)
        if not 1.0 < self.lam < 2.0:
            raise ConfigError(f"tsm.lam: must be in (1, 2) (eq. 6), got {self.lam}")
        if not self.a1 > 1.0:
            raise ConfigError(f"tsm.a1: must be > 1 (eq. 10), got {self.a1}")
        if not 0.0 < self.a2 < 1.0:
            raise ConfigError(f"tsm.a2: must be in (0, 1) (eq. 10), got {self.a2}")
        _non_negative("tsm.eps_n", self.eps_n)
        if not self.gamma >= 0:
            raise ConfigError(f"tsm.gamma: the adaptation rate must be >= 0 (0: no adaptation; the "
                              f"sign is tsm.adaptation_sign), got {self.gamma}")
        _positive("tsm.rbf_width", self.rbf_width)
        if not self.rbf_centres:
            raise ConfigError("tsm.rbf_centres: must list at least one centre")
        if self.adaptation_sign not in (-1.0, 1.0, 0.0):
            raise ConfigError(f"tsm.adaptation_sign: allowed -1, 0 or 1, got {self.adaptation_sign}")


@dataclass(frozen=True)
class GFTSMConfig:
    """Fixed constants of the GFTSM baseline (Yu & Man): surface exponent q0/p0, reach exponent q/p."""
    q0: int = 3
    p0: int = 5
    q: int = 3
    p: int = 5
    singularity_guard: float = 1e-3   # rad: |e| is floored at this in |e|^(q0/p0 - 1)

    def __post_init__(self):
        _coerce_fields("gftsm", self)
        for key in ("q0", "p0", "q", "p"):
            _int_range(f"gftsm.{key}", getattr(self, key), 1, 1000)
        if not self.q0 < self.p0:
            raise ConfigError(f"gftsm.q0: must be < gftsm.p0 ({self.p0}), got {self.q0}")
        if not self.q < self.p:
            raise ConfigError(f"gftsm.q: must be < gftsm.p ({self.p}), got {self.q}")
        _positive("gftsm.singularity_guard", self.singularity_guard)


GAIN_NAMES = {**CONTROLLER_GAINS, "paper_tuned": CONTROLLER_GAINS["alssa_rbftsm"]}


def _gain_value_rule(key: str, name: str, value: float) -> None:
    """alpha and beta (the surface) must be > 0; every reaching-law gain >= 0."""
    if name in POSITIVE_GAINS:
        if not value > 0:
            raise ConfigError(f"{key}: the surface gain {name} must be > 0, got {value}")
    elif not value >= 0:
        raise ConfigError(f"{key}: gain {name} must be >= 0, got {value}")


def _gain_table(section: str, value: Any) -> GainTable:
    """A complete, checked GainTable for `section` (a controller or paper_tuned) in gain order."""
    names = GAIN_NAMES[section]
    if not isinstance(value, Mapping):
        raise ConfigError(f"gains.{section}: expected a table of {', '.join(names)}, got {value!r}")
    for k in value:
        if k not in names:
            raise ConfigError(f"unknown key 'gains.{section}.{k}'; allowed: {', '.join(names)}")
    missing = [k for k in names if k not in value]
    if missing:
        raise ConfigError(f"gains.{section}: missing {', '.join(missing)} (needs {', '.join(names)})")
    out = []
    for k in names:
        v = _coerce(f"gains.{section}.{k}", value[k], float, None)
        _gain_value_rule(f"gains.{section}.{k}", k, v)
        out.append((k, v))
    return GainTable(out)


def _gains(**values) -> Any:
    return field(default_factory=lambda: GainTable(values))


@dataclass(frozen=True)
class GainsConfig:
    """Gains per controller, each a GainTable name -> value (cfg.gains.gftsm["phi"] or .phi)."""
    alssa_rbftsm: GainTable = _gains(alpha=2.0, beta=0.4, k1=0.5, k2=0.5, k3=0.5, k4=0.5)
    rbf_fntsm: GainTable = _gains(alpha=2.0, beta=0.4, k1=0.5, k2=0.5, k3=0.5, k4=0.5)
    gftsm: GainTable = _gains(alpha=2.0, beta=0.4, phi=0.5, gamma=0.5)
    paper_tuned: GainTable = _gains(alpha=2.7, beta=1.8, k1=0.1, k2=0.8, k3=1.4, k4=1.5)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, _gain_table(f.name, getattr(self, f.name)))




@dataclass(frozen=True)
class SearchConfig:
    """Gain search (SPEC 5). Bounds are per decision variable, in gain order; () = [0.1, 3] each."""
    controller: str = "alssa_rbftsm"  # registry.CONTROLLER_NAMES
    optimizer: str = "alssa"          # registry.OPTIMIZER_NAMES
    optimizers: tuple[str, ...] = ()  # compare several (configs/alssa-vs-ssa.toml); overrides optimizer
    population: int = 30
    iterations: int = 500
    seed: int = 0
    runs: int = 1                     # K independent searches batched as K x population rollouts
    lower: tuple[float, ...] = ()     # () : 0.1 for every gain of the controller
    upper: tuple[float, ...] = ()     # () : 3.0 for every gain of the controller
    w_max: float = ALSSA_DEFAULTS["w_max"]
    w_min: float = ALSSA_DEFAULTS["w_min"]
    b0: float = ALSSA_DEFAULTS["b0"]
    k0: float = ALSSA_DEFAULTS["k0"]
    progress_every: int = 10          # iterations between progress-bar updates
    devices: int = 1                  # shard the rollout batch over this many devices (0: all)
    # gradient refinement (alssa_jax.refine, engineer "opt"): optax Adam steps from the best run's
    # gains, 0 = off
    refine_steps: int = 0
    refine_learning_rate: float = 0.05   # Adam step size in the box's logit coordinates
    refine_surrogate_eps: float = 0.0    # > 0: the gradient pass differentiates the switching
                                         # sgn terms as tanh(x / eps) (forward values unchanged)
    refine_penalty: float = 1.0          # with objective.max_torque: weight of the smooth hinge
                                         # on the relative peak-torque excess in the gradient
                                         # pass (0: the search's 1e20 step there too)
    refine_mode: str = "forward"         # how the gradient is taken: "forward" (D tangents, no
                                         # tape) or "reverse" (a backward pass); refine.py
    refine_checkpoint: str = "none"      # what reverse mode stores: "none", "step" (carry per
                                         # step), "nested" (sqrt(K) carries); refine.py
    log_space: bool = False           # search log(gains) in [log lower, log upper] (every optimiser)

    def __post_init__(self):
        if isinstance(self.controller, str) and self.controller in GAIN_NAMES:
            for key in ("lower", "upper"):   # a scalar bound broadcasts to every gain
                v = getattr(self, key)
                if isinstance(v, (int, float)) and not isinstance(v, bool):
                    object.__setattr__(self, key, (v,) * len(GAIN_NAMES[self.controller]))
        _coerce_fields("search", self)
        _one_of("search.controller", self.controller, CONTROLLER_NAMES)
        _one_of("search.optimizer", self.optimizer, OPTIMIZER_NAMES)
        for k, n in enumerate(self.optimizers):
            _one_of("search.optimizers", n, OPTIMIZER_NAMES)
            if n in self.optimizers[:k]:
                raise ConfigError(f"search.optimizers: {n!r} is listed twice; give each optimiser once")
        _int_range("search.population", self.population, 1, MAX_POPULATION)
        for n in self.optimizers or (self.optimizer,):
            if self.population < MIN_POPULATION.get(n, 1):
                raise ConfigError(f"search.population: {n} needs at least {MIN_POPULATION[n]} "
                                  f"candidates an iteration, got {self.population}")
        _int_range("search.iterations", self.iterations, 1, MAX_ITERATIONS)
        _int_range("search.runs", self.runs, 1, MAX_RUNS)
        if self.runs * self.population > MAX_BATCH:
            raise ConfigError(f"search.runs: runs x population = {self.runs * self.population} "
                              f"rollouts a batch; at most {MAX_BATCH} are allowed")
        _int_range("search.seed", self.seed, 0, MAX_SEED - self.runs + 1,
                   f" (seeds seed .. seed + runs - 1 must be <= {MAX_SEED})")
        _int_range("search.progress_every", self.progress_every, 1, MAX_ITERATIONS)
        _int_range("search.devices", self.devices, 0, MAX_DEVICES, " (0 = all devices)")
        _int_range("search.refine_steps", self.refine_steps, 0, MAX_ITERATIONS, " (0 = no refinement)")
        _positive("search.refine_learning_rate", self.refine_learning_rate)
        for key in ("refine_surrogate_eps", "refine_penalty"):
            value = getattr(self, key)
            if not 0.0 <= value < math.inf:
                raise ConfigError(f"search.{key}: must be finite and >= 0"
                                  f"{' (0 = off)' if key == 'refine_surrogate_eps' else ''}, got {value!r}")
        _one_of("search.refine_mode", self.refine_mode, REFINE_MODES)
        _one_of("search.refine_checkpoint", self.refine_checkpoint, CHECKPOINTS)
        if self.refine_checkpoint != "none" and self.refine_mode != "reverse":
            raise ConfigError(f"search.refine_checkpoint: {self.refine_checkpoint!r} applies to "
                              f"search.refine_mode = \"reverse\" only (forward mode stores no "
                              f"steps); set that, or leave refine_checkpoint = \"none\"")
        names = GAIN_NAMES[self.controller]
        for key, default in (("lower", 0.1), ("upper", 3.0)):
            given = getattr(self, key)
            if not given:
                object.__setattr__(self, key, (default,) * len(names))
            elif len(given) != len(names):
                raise ConfigError(f"search.{key}: expected {len(names)} values for {self.controller} "
                                  f"({', '.join(names)}), got {len(given)}")
        for i, (lo, hi) in enumerate(zip(self.lower, self.upper)):
            if not lo < hi:
                raise ConfigError(f"search.lower[{i}]: must be < search.upper[{i}] ({hi}), got {lo}")
            _gain_value_rule(f"search.lower[{i}]", names[i], lo)
        if self.log_space and not all(lo > 0 for lo in self.lower):
            raise ConfigError(f"search.log_space: needs search.lower > 0 (log of the box), got "
                              f"{list(self.lower)}")
        if not 0.0 <= self.w_min <= self.w_max:
            raise ConfigError(f"search.w_max: the inertia weight must fall, 0 <= search.w_min "
                              f"({self.w_min}) <= search.w_max, got {self.w_max}")
        _positive("search.b0", self.b0)
        _non_negative("search.k0", self.k0)


AGGREGATE_RULES = ("mean", "worst", "cvar")   # objective.AGGREGATES (kept here: no import cycle)
SCENARIO_FIELDS = ("model_scale", "disturbance_amplitude", "disturbance_frequency",
                   "viscous_friction", "coulomb_friction", "payload_mass", "initial_position",
                   "initial_velocity")   # scenarios.FIELDS
MAX_SCENARIOS = 100_000
MAX_SWEEP = 1000


def _per_joint(key: str, value: Any) -> Any:
    """A scalar torque limit broadcasts to the 6 joints."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return (value,) * 6
    return value


@dataclass(frozen=True)
class ObjectiveConfig:
    """What the search minimises (objective.py): weighted cost terms, a hard peak-torque limit,
    and the rule that aggregates a candidate's S scenario values. The defaults are the paper's J."""
    tracking: float = 1.0              # weight of J, eq. 34 (1/rad)
    torque_variation: float = 0.0      # weight of sum_j TV_j (1/(N m))
    peak_torque: float = 0.0           # weight of max_j max_k |tau_j| (1/(N m))
    steady_mean: float = 0.0           # weight of mean_j steady-window mean |e_j| (1/rad)
    steady_max: float = 0.0            # weight of max_j steady-window max |e_j| (1/rad)
    max_torque: tuple[float, ...] = () # N m, 6 values or a scalar; () = no limit. Commanded peak
                                       # |tau_j| beyond it: infeasible (ranks behind every feasible)
    max_torque_sweep: tuple[float, ...] = ()  # N m, a Pareto front in one batch: one search per
                                       # value (the same limit on every joint); overrides max_torque
    aggregate: str = "mean"            # "mean" | "worst" | "cvar" over the scenarios
    cvar_level: float = 0.9            # cvar: the mean of the worst ceil((1 - level) S) scenarios

    def __post_init__(self):
        object.__setattr__(self, "max_torque", _per_joint("objective.max_torque", self.max_torque))
        if isinstance(self.max_torque_sweep, (int, float)) and not isinstance(self.max_torque_sweep, bool):
            object.__setattr__(self, "max_torque_sweep", (self.max_torque_sweep,))
        _coerce_fields("objective", self)
        for key in ("tracking", "torque_variation", "peak_torque", "steady_mean", "steady_max"):
            _non_negative(f"objective.{key}", getattr(self, key))
        if not any(getattr(self, k) for k in ("tracking", "torque_variation", "peak_torque",
                                               "steady_mean", "steady_max")):
            raise ConfigError("objective.tracking: at least one objective weight must be > 0")
        if self.max_torque and len(self.max_torque) != 6:
            raise ConfigError(f"objective.max_torque: expected 6 values (N m) or one, got "
                              f"{len(self.max_torque)}")
        for i, v in enumerate(self.max_torque):
            _positive(f"objective.max_torque[{i}]", v)
        if len(self.max_torque_sweep) > MAX_SWEEP:
            raise ConfigError(f"objective.max_torque_sweep: at most {MAX_SWEEP} values, got "
                              f"{len(self.max_torque_sweep)}")
        for i, v in enumerate(self.max_torque_sweep):
            _positive(f"objective.max_torque_sweep[{i}]", v)
        _one_of("objective.aggregate", self.aggregate, AGGREGATE_RULES)
        if not 0.0 <= self.cvar_level < 1.0:
            raise ConfigError(f"objective.cvar_level: must be in [0, 1), got {self.cvar_level}")


@dataclass(frozen=True)
class ScenariosConfig:
    """Robust tuning: S scenarios drawn uniformly with a seed from [low, high] ranges (scenarios.py).
    A field not given stays at its nominal (plant/task) value. count = 0: the nominal scenario
    only. heldout: alssa-tune also evaluates the tuned, paper-tuned and nominal-tuned gains on
    the held-out grid of the same ranges."""
    count: int = 0
    seed: int = 0
    model_scale: tuple[float, ...] = ()            # [low, high], 1
    disturbance_amplitude: tuple[float, ...] = ()  # N m
    disturbance_frequency: tuple[float, ...] = ()  # rad/s
    viscous_friction: tuple[float, ...] = ()       # N m s/rad
    coulomb_friction: tuple[float, ...] = ()       # N m
    payload_mass: tuple[float, ...] = ()           # kg on the flange
    initial_position: tuple[float, ...] = ()       # rad, every joint
    initial_velocity: tuple[float, ...] = ()       # rad/s, every joint
    heldout: bool = False
    heldout_points: int = 729          # the grid's size cap (3^n levels, else 2^n corners + centre)

    def __post_init__(self):
        _coerce_fields("scenarios", self)
        _int_range("scenarios.count", self.count, 0, MAX_SCENARIOS, " (0 = the nominal scenario only)")
        _int_range("scenarios.seed", self.seed, 0, MAX_SEED)
        _int_range("scenarios.heldout_points", self.heldout_points, 1, MAX_SCENARIOS)
        for name in SCENARIO_FIELDS:
            rng = getattr(self, name)
            if rng and (len(rng) != 2 or not rng[0] <= rng[1]):
                raise ConfigError(f"scenarios.{name}: expected [low, high] with low <= high, got {list(rng)}")
            if rng and name in ("model_scale",) and not rng[0] > 0:
                raise ConfigError(f"scenarios.{name}: must be > 0, got {list(rng)}")
            if rng and name in ("disturbance_amplitude", "disturbance_frequency", "viscous_friction",
                                "coulomb_friction", "payload_mass") and not rng[0] >= 0:
                raise ConfigError(f"scenarios.{name}: must be >= 0, got {list(rng)}")
        if self.heldout and not self.ranges():
            raise ConfigError("scenarios.heldout: needs at least one scenario range to make a grid of")
        if self.heldout:
            from .scenarios import grid_size      # numpy only

            size = grid_size(self.ranges(), self.heldout_points)
            if size > self.heldout_points:
                varying = sum(1 for lo, hi in self.ranges().values() if hi > lo)
                raise ConfigError(f"scenarios.heldout_points: {varying} varying fields make a "
                                  f"held-out grid of at least {size} points (2^{varying} corners + "
                                  f"the centre), more than {self.heldout_points}; raise it or "
                                  f"vary fewer fields")

    def ranges(self) -> dict[str, tuple[float, float]]:
        """The given ranges, field -> (low, high)."""
        return {n: tuple(getattr(self, n)) for n in SCENARIO_FIELDS if getattr(self, n)}


@dataclass(frozen=True)
class ReportConfig:
    """What alssa-tune writes besides the search result."""
    baselines: tuple[str, ...] = ("gftsm", "rbf_fntsm")
    figures: bool = True

    def __post_init__(self):
        _coerce_fields("report", self)
        for b in self.baselines:
            _one_of("report.baselines", b, CONTROLLER_NAMES)


@dataclass(frozen=True)
class Config:
    """A whole run. Validated on construction; == and hash ignore `source`."""
    sim: SimConfig = SimConfig()
    plant: PlantConfig = PlantConfig()
    task: TaskConfig = TaskConfig()
    tsm: TSMConfig = TSMConfig()
    gftsm: GFTSMConfig = GFTSMConfig()
    gains: GainsConfig = GainsConfig()
    search: SearchConfig = SearchConfig()
    report: ReportConfig = ReportConfig()
    objective: ObjectiveConfig = ObjectiveConfig()
    scenarios: ScenariosConfig = ScenariosConfig()
    source: str = field(default="", compare=False)   # the file it was read from (not a TOML key)

    def __post_init__(self):
        for name, cls in _SECTION_TYPES.items():
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"[{name}]: expected a {cls.__name__}, got {getattr(self, name)!r}")
        se = self.search
        batch = (se.runs * se.population * max(1, self.scenarios.count)
                 * max(1, len(self.objective.max_torque_sweep)))
        if batch > MAX_BATCH:
            raise ConfigError(f"scenarios.count: runs x population x scenarios x sweep values = "
                              f"{batch} rollouts a batch; at most {MAX_BATCH} are allowed")
        arm_steps = self.arm_steps()
        if arm_steps > MAX_ARM_STEPS:
            raise ConfigError(f"search.iterations: population x iterations x runs x steps = "
                              f"{arm_steps:.3g} arm-steps; at most {MAX_ARM_STEPS:.0e} are allowed")

    def replace(self, **sections: Any) -> "Config":
        return dataclasses.replace(self, **sections)

    def key(self) -> tuple:
        """The config's content as a hashable tuple (no source path): an engine-cache key."""
        return tuple(getattr(self, name) for name in _SECTION_TYPES)

    def rollouts_per_iteration(self) -> int:
        """The rollouts one search iteration evaluates as one batch: population x runs x scenarios
        x sweep values (several optimisers search one after another)."""
        se = self.search
        return (se.population * se.runs * max(1, self.scenarios.count)
                * max(1, len(self.objective.max_torque_sweep)))

    def arm_steps(self) -> int:
        """Arm-steps the search simulates: rollouts an iteration x iterations x optimisers x steps."""
        se = self.search
        return (self.rollouts_per_iteration() * se.iterations * max(1, len(se.optimizers))
                * self.sim.num_steps)


_SECTION_TYPES = {"sim": SimConfig, "plant": PlantConfig, "task": TaskConfig, "tsm": TSMConfig,
                  "gftsm": GFTSMConfig, "gains": GainsConfig, "search": SearchConfig,
                  "report": ReportConfig, "objective": ObjectiveConfig,
                  "scenarios": ScenariosConfig}


def _build_section(name: str, cls: type, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}]: expected a table, got {table!r}")
    fields = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            raise ConfigError(f"unknown key '{name}.{key}'; allowed: {', '.join(fields)}")
    return cls(**table)


def from_dict(data: dict, base_dir: Path | None = None, source: str = "") -> Config:
    """Build a validated Config from a parsed TOML table (plant.model relative to base_dir)."""
    if not isinstance(data, dict):
        raise ConfigError("config: expected a table at the top level")
    sections = {}
    for name, table in data.items():
        if name not in _SECTION_TYPES:
            raise ConfigError(f"unknown section '[{name}]'; allowed: {', '.join(_SECTION_TYPES)}")
        if not isinstance(table, dict):
            raise ConfigError(f"[{name}]: expected a table, got {table!r}")
        if name == "plant" and base_dir is not None and isinstance(table.get("model"), str):
            model = Path(table["model"]).expanduser()
            table = {**table, "model": str(model if model.is_absolute() else (base_dir / model).resolve())}
        if name == "gains":
            defaults = GainsConfig()
            merged = {}
            for cname, gtable in table.items():
                if cname not in GAIN_NAMES:
                    raise ConfigError(f"unknown key 'gains.{cname}'; allowed: {', '.join(GAIN_NAMES)}")
                if not isinstance(gtable, dict):
                    raise ConfigError(f"gains.{cname}: expected a table, got {gtable!r}")
                for k in gtable:
                    if k not in GAIN_NAMES[cname]:
                        raise ConfigError(f"unknown key 'gains.{cname}.{k}'; allowed: "
                                          f"{', '.join(GAIN_NAMES[cname])}")
                merged[cname] = {**getattr(defaults, cname), **gtable}
            sections[name] = GainsConfig(**merged)
        else:
            sections[name] = _build_section(name, _SECTION_TYPES[name], table)
    return Config(**sections, source=source)


def _read_text(path: Path) -> str:
    """The config file's text; every way of failing is one ConfigError line naming the file."""
    if path.is_dir():
        raise ConfigError(f"config file {path}: is a directory, not a TOML file")
    if not path.exists():
        raise ConfigError(f"config file not found: {path}")
    if not path.is_file():
        raise ConfigError(f"config file {path}: not a regular file")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"config file {path}: cannot be read: {exc.strerror or exc}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {path}: larger than {MAX_CONFIG_BYTES} bytes; not a config")
    try:                # utf-8-sig: a byte-order mark (Windows editors write one) is dropped
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ConfigError(f"config file {path}: not UTF-8 text (byte 0x{raw[exc.start]:02x} on "
                          f"line {line}); TOML files must be UTF-8") from None


def load_config(path: str | os.PathLike, overrides: list[str] | tuple[str, ...] | None = None) -> Config:
    """Read a TOML config file, apply `section.key=value` overrides, validate."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"load_config: path must be a str or os.PathLike, got {type(path).__name__}")
    if overrides is not None and (isinstance(overrides, (str, bytes)) or not isinstance(overrides, (list, tuple))):
        raise TypeError(f"load_config: overrides must be a list of 'section.key=value' strings, "
                        f"got {type(overrides).__name__} {overrides!r}")
    for item in overrides or ():
        if not isinstance(item, str):
            raise TypeError(f"load_config: each override must be a 'section.key=value' string, got {item!r}")
    path = Path(path)
    text = _read_text(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return from_overrides(data, overrides, base_dir=path.resolve().parent, source=str(path))


def from_overrides(data: dict, overrides=(), base_dir: Path | None = None, source: str = "") -> Config:
    """`from_dict` of data (a parsed TOML table, changed in place) after each `section.key=value`
    of overrides; `from_overrides({}, overrides)` is the defaults with the overrides."""
    for item in overrides or ():
        apply_override(data, item)
    return from_dict(data, base_dir=base_dir, source=source)


def apply_override(data: dict, item: str) -> None:
    """Apply one `section.key=value` (value in TOML syntax; bare words are strings) to data."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    dotted, raw = item.split("=", 1)
    parts = [p.strip() for p in dotted.strip().split(".")]
    if len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    table = data
    for part in parts[:-1]:
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise ConfigError(f"--set {item!r}: {part} is not a table")
    table[parts[-1]] = value


def _portable_path(path: str, relative_to: Path | None) -> str:
    """path relative to relative_to where possible (so a written record means the same anywhere)."""
    if relative_to is None or not path:
        return path
    try:
        return os.path.relpath(Path(path).resolve(), Path(relative_to).resolve())
    except ValueError:     # another drive (Windows)
        return path


def to_toml(cfg: Config, *, relative_to: str | os.PathLike | None = None) -> str:
    """The resolved config as TOML text (every key, defaults included).

    relative_to: the directory the text will be written to; plant.model and the header's source
    are then written relative to it, so that the file loads the same model wherever it is moved
    with its model (None: absolute paths).
    """
    rel = None if relative_to is None else Path(relative_to)
    source = _portable_path(cfg.source, rel) if cfg.source else "defaults"
    lines = [f"# resolved alssa_jax config (from {source})"]

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)

    for name in _SECTION_TYPES:
        section = getattr(cfg, name)
        if name == "gains":
            for cname in GAIN_NAMES:
                lines += ["", f"[gains.{cname}]"]
                lines += [f"{k} = {fmt(v)}" for k, v in getattr(section, cname).items()]
            continue
        lines += ["", f"[{name}]"]
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            if name == "plant" and f.name == "model":
                value = _portable_path(value, rel)
            lines.append(f"{f.name} = {fmt(value)}")
    return "\n".join(lines) + "\n"
