"""The three sliding-mode controllers (SPEC 3) as pure functions.

A controller is `step(gains, state, obs, t) -> (tau, state)`: gains and state are pytrees, obs is
an `Observation`, t in s, tau in N m. Each law is written once, over the namespace `joints.xp_of`
of its inputs and the joint-axis reductions of `joints.py`, so the same law runs jitted in JAX
(the scan executor), per joint inside the one GPU kernel (`fused_rollout.py`, `joints.PerJoint`)
and in plain numpy (the MuJoCo C reference loop in `reference.py`). In the array layout every
array may carry leading batch axes: joints are the last axis, (..., 6); the mass matrix is
(..., 6, 6); RBF weights are (..., m, 6).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

from .config import Config, GAIN_NAMES, GFTSMConfig, TSMConfig
from .joints import (concat, matvec, rbf_features, rbf_output, rbf_step, rbf_zeros,
                     switching_sign, xp_of)
from .types import NUM_JOINTS

_xp = xp_of


class Observation(NamedTuple):
    """What the controller sees at the start of a step. Angles rad, rates rad/s, N m, kg m^2."""
    q: Any           # (..., 6) joint angles
    qvel: Any        # (..., 6) joint rates
    q_ref: Any       # (..., 6) q_d
    qvel_ref: Any    # (..., 6) qdot_d
    qacc_ref: Any    # (..., 6) qddot_d
    mass: Any        # (..., 6, 6) the model's M(q); the nominal M0 = model_scale * mass
    bias: Any        # (..., 6) the model's C qdot + G; the nominal C0 qdot + G0 = model_scale * bias
    model_scale: Any  # (...) the nominal model's scale (SPEC: 0.8), per rollout


class TSMGains(NamedTuple):
    """The six tuned gains of ALSSA-RBFTSM / RBF-FNTSM (eq. 6, 12)."""
    alpha: Any
    beta: Any
    k1: Any
    k2: Any
    k3: Any
    k4: Any


class GFTSMGains(NamedTuple):
    """GFTSM gains: surface alpha, beta (eq. 6 form); reaching law phi (linear), gamma (power)."""
    alpha: Any
    beta: Any
    phi: Any
    gamma: Any


class RBFState(NamedTuple):
    weights: Any     # (..., m, 6) W_hat, W_hat(0) = 0


class NoState(NamedTuple):
    pass


# -- building blocks -------------------------------------------------------------------------

def bipolar_sigmoid(x):
    """2 / (1 + e^-x) - 1 = tanh(x / 2): odd, in (-1, 1). SPEC 3 reads eq. 11-13's sigmoid so."""
    return _xp(x).tanh(0.5 * x)


def _powers(mag, *exponents):
    """mag ** a for each a, sharing one log (pow is log + exp; transcendentals dominate a step).

    mag >= 0. Where mag == 0 the result is 0 for every exponent (the callers multiply it by
    sgn or tanh of 0, so 0 ** 0 = 1 would not change their value).
    """
    xp = _xp(mag)
    positive = mag > 0
    log = xp.log(xp.where(positive, mag, 1.0))
    return tuple(xp.where(positive, xp.exp(a * log), 0.0) for a in exponents)


def _surface(alpha, beta, e, edot, pow_lam):
    """Eq. 6 given |e|^lam already computed."""
    return edot + alpha * e + beta * pow_lam * _xp(e).sign(e)


def sliding_surface(alpha, beta, lam, e, edot):
    """Eq. 6: s = edot + alpha e + beta |e|^lam sgn(e)."""
    (pow_lam,) = _powers(_xp(e).abs(e), lam)
    return _surface(alpha, beta, e, edot, pow_lam)


def adaptive_exponent(s, a1, a2):
    """Eq. 10, element-wise: max(a1, |s|) where |s| >= 1, else min(a2, |s|)."""
    xp = _xp(s)
    mag = xp.abs(s)
    return xp.where(mag >= 1.0, xp.maximum(a1, mag), xp.minimum(a2, mag))


def novel_reaching(gains: TSMGains, s, a1, a2):
    """Eq. 12's right-hand side, negated: k1|s|^a1 sig(s) + k2|s|^a2 tanh(s) + k3|s|^a3 f(s) + k4 s."""
    xp = _xp(s)
    mag = xp.abs(s)
    p1, p2, p3 = _powers(mag, a1, a2, adaptive_exponent(s, a1, a2))
    sig, tanh = bipolar_sigmoid(s), xp.tanh(s)
    f = xp.where(mag >= 1.0, sig, tanh)                                # eq. 11
    return gains.k1 * p1 * sig + gains.k2 * p2 * tanh + gains.k3 * p3 * f + gains.k4 * s


def multipower_reaching(gains: TSMGains, s, a1, a2):
    """Eq. 9's right-hand side, negated (the traditional law, sgn everywhere)."""
    xp = _xp(s)
    mag, sgn = xp.abs(s), switching_sign(s)
    p1, p2, p3 = _powers(mag, a1, a2, adaptive_exponent(s, a1, a2))
    return (gains.k1 * p1 + gains.k2 * p2 + gains.k3 * p3) * sgn + gains.k4 * s


def rbf_update(weights, h, s, gamma, dt, sign=-1.0):
    """Forward-Euler step of the adaptive law W_dot = sign * gamma h s^T (SPEC 3: sign = -1).

    With e = q - q_d and f_hat added to tau (eq. 22), V_dot <= 0 (eq. 25) needs sign = -1; the
    paper's printed +gamma h s^T belongs to e = q_d - q.
    """
    return rbf_step(weights, h, s, sign * gamma * dt)


# -- the controllers --------------------------------------------------------------------------

class Controller(NamedTuple):
    """A controller: its pure functions and how its gains are named and made."""
    name: str
    gain_names: tuple[str, ...]
    gains_type: type
    init: Callable[..., Any]       # init(q) -> state W(0), in q's layout (q: a (..., 6) template)
    step: Callable[..., Any]       # step(gains, state, obs, t) -> (tau, state)
    surface: Callable[..., Any]    # surface(gains, obs) -> s (..., 6)

    def gains(self, values) -> Any:
        """Gains from a mapping name -> value, or from a (..., D) vector in gain order."""
        if isinstance(values, dict):
            unknown = sorted(set(values) - set(self.gain_names))
            if unknown:
                raise ValueError(f"{self.name} gains: unknown {', '.join(unknown)}; expected "
                                 f"{', '.join(self.gain_names)}")
            return self.gains_type(**{k: values[k] for k in self.gain_names})
        dim = len(self.gain_names)
        if getattr(values, "ndim", 0) < 1 or values.shape[-1] != dim:
            raise ValueError(f"{self.name} gains: expected shape (..., {dim}) "
                             f"({', '.join(self.gain_names)}), got {getattr(values, 'shape', ())}")
        return self.gains_type(*(values[..., i] for i in range(dim)))


def _tsm_controller(name: str, cfg: TSMConfig, dt: float, reaching: Callable) -> Controller:
    """ALSSA-RBFTSM (novel reaching law) or RBF-FNTSM (multi-power law): eq. 6-22."""

    def surface(gains: TSMGains, obs: Observation):
        e, edot = obs.q - obs.q_ref, obs.qvel - obs.qvel_ref
        return sliding_surface(gains.alpha, gains.beta, cfg.lam, e, edot)

    def init(q):
        return RBFState(rbf_zeros(len(cfg.rbf_centres), q))

    def step(gains: TSMGains, state: RBFState, obs: Observation, t):
        xp = _xp(obs.q)
        e, edot = obs.q - obs.q_ref, obs.qvel - obs.qvel_ref
        pow_lam, pow_lam1 = _powers(xp.abs(e), cfg.lam, cfg.lam - 1.0)   # one log for both
        s = _surface(gains.alpha, gains.beta, e, edot, pow_lam)                 # eq. 6
        # eq. 8's nominal equivalent control less eq. 13's switching control, both M0 times an
        # acceleration: u_eq - u_sw = M0 (qacc_d - alpha edot - beta lam |e|^(lam-1) edot
        # - reaching) + C0 qdot + G0, one product with M (M0 = model_scale M)
        accel = (obs.qacc_ref - (gains.alpha * edot + gains.beta * cfg.lam * pow_lam1 * edot)
                 - reaching(gains, s, cfg.a1, cfg.a2))
        u = obs.model_scale * (matvec(obs.mass, accel) + obs.bias)
        h = rbf_features(concat(e, edot), cfg.rbf_centres, cfg.rbf_width)
        f_hat = rbf_output(state.weights, h)                            # eq. 16, W_hat before update
        v = cfg.eps_n * switching_sign(s)                               # eq. 21
        tau = u + f_hat - v                                             # eq. 22
        weights = rbf_update(state.weights, h, s, cfg.gamma, dt, cfg.adaptation_sign)
        return tau, RBFState(weights)

    return Controller(name, GAIN_NAMES[name], TSMGains, init, step, surface)


def _gftsm_controller(cfg: GFTSMConfig) -> Controller:
    """GFTSM baseline (Yu & Man global fast terminal SM), no RBF net, no robust term:
    s = edot + alpha e + beta |e|^(q0/p0) sgn(e), reaching s_dot = -phi s - gamma |s|^(q/p) sgn(s).
    The |e|^(q0/p0 - 1) of s_dot is singular at e = 0; |e| is floored at cfg.singularity_guard.
    """
    r_surface, r_reach = cfg.q0 / cfg.p0, cfg.q / cfg.p

    def surface(gains: GFTSMGains, obs: Observation):
        e, edot = obs.q - obs.q_ref, obs.qvel - obs.qvel_ref
        return sliding_surface(gains.alpha, gains.beta, r_surface, e, edot)

    def init(q):
        return NoState()

    def step(gains: GFTSMGains, state: NoState, obs: Observation, t):
        xp = _xp(obs.q)
        e, edot = obs.q - obs.q_ref, obs.qvel - obs.qvel_ref
        s = sliding_surface(gains.alpha, gains.beta, r_surface, e, edot)
        (guarded,) = _powers(xp.maximum(xp.abs(e), cfg.singularity_guard), r_surface - 1.0)
        (reach,) = _powers(xp.abs(s), r_reach)
        s_dot = -gains.phi * s - gains.gamma * reach * switching_sign(s)
        accel = obs.qacc_ref - gains.alpha * edot - gains.beta * r_surface * guarded * edot + s_dot
        return obs.model_scale * (matvec(obs.mass, accel) + obs.bias), state

    return Controller("gftsm", GAIN_NAMES["gftsm"], GFTSMGains, init, step, surface)


CONTROLLERS: dict[str, Callable[[Config], Controller]] = {
    "alssa_rbftsm": lambda cfg: _tsm_controller("alssa_rbftsm", cfg.tsm, cfg.sim.dt, novel_reaching),
    "rbf_fntsm": lambda cfg: _tsm_controller("rbf_fntsm", cfg.tsm, cfg.sim.dt, multipower_reaching),
    "gftsm": lambda cfg: _gftsm_controller(cfg.gftsm),
}


def make_controller(name: str, cfg: Config) -> Controller:
    """The controller registered under `name`, built with cfg's fixed constants."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; allowed: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name](cfg)


def default_gains(name: str, cfg: Config) -> dict[str, float]:
    """The config's gains for controller `name` (SPEC: the paper's initial gains)."""
    return dict(getattr(cfg.gains, name))
