"""Cart-pole swing-up (PILCO's reference scenario ``cartPole``) as pure functions and a Gymnasium
env.

State ``x = [p, v, omega, theta]``: cart position (m), cart velocity (m/s), angular velocity of
the pole (rad/s), angle of the pole (rad, anti-clockwise from hanging down, not wrapped; upright
is ``pi``). Action ``u = [F]``: horizontal force on the cart (N).

The pole is a uniform rod of mass ``m`` and length ``l`` (centre of mass at ``l/2``, inertia
``m l^2 / 12`` about it) on a cart of mass ``M`` with viscous friction ``b`` against the ground.
From the Lagrangian ``T = (M + m) v^2 / 2 + m l v omega cos(theta) / 2 + m l^2 omega^2 / 6``,
``V = -m g l cos(theta) / 2``::

    dv/dt     = (4 F - 4 b v + 2 m l omega^2 sin(theta) + 3 m g sin(theta) cos(theta))
                / (4 (M + m) - 3 m cos(theta)^2)
    domega/dt = -3 (dv/dt cos(theta) + g sin(theta)) / (2 l)
    dp/dt = v,  dtheta/dt = omega

(the equations of PILCO's ``scenarios/cartPole/dynamics_cp.m`` and Deisenroth's thesis, App. C;
derived here independently, mirrored to our angle convention). The pole's tip is at
``(p + l sin(theta), -l cos(theta))``; its goal is upright above the cart's rest point,
``(0, l)``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from pilco_agent.envs._ode_env import (
    DEFAULT_ATOL,
    DEFAULT_METHOD,
    DEFAULT_RTOL,
    Canvas,
    ODEEnv,
    check_params,
    check_state,
    check_state_action,
    draw_chain,
    finite_number,
    integrate_zoh,
)

__all__ = [
    "CARTPOLE_STATE_NAMES",
    "CartPoleParams",
    "CartPoleSwingUpEnv",
    "cartpole_dynamics",
    "cartpole_energy",
    "cartpole_momentum",
    "cartpole_step",
    "cartpole_tip",
    "cartpole_tip_distance",
]

CARTPOLE_STATE_NAMES = ("cart position", "cart velocity", "angular velocity", "angle")


@dataclasses.dataclass(frozen=True)
class CartPoleParams:
    """Physical parameters (SI units): cart mass ``M`` (kg), pole mass ``m`` (kg, ``0`` allowed:
    a massless pole), pole length ``l`` (m), cart friction ``b`` (N s/m), gravity ``g``
    (m/s^2). Defaults: PILCO's ``dynamics_cp.m``."""

    M: float = 0.5
    m: float = 0.5
    l: float = 0.5
    b: float = 0.1
    g: float = 9.82

    def __post_init__(self):
        object.__setattr__(self, "M", finite_number(self.M, "M", minimum=0.0, strictly=True))
        object.__setattr__(self, "m", finite_number(self.m, "m", minimum=0.0))
        object.__setattr__(self, "l", finite_number(self.l, "l", minimum=0.0, strictly=True))
        object.__setattr__(self, "b", finite_number(self.b, "b", minimum=0.0))
        object.__setattr__(self, "g", finite_number(self.g, "g", minimum=0.0))

    @property
    def small_angle_frequency(self) -> float:
        """Angular frequency (rad/s) of small free oscillations about hanging, ``b = 0``, cart
        free: ``sqrt(6 g (M + m) / (l (4 M + m)))`` (``sqrt(3 g / (2 l))`` for a fixed pivot,
        ``M -> inf``)."""
        return float(np.sqrt(6.0 * self.g * (self.M + self.m) / (self.l * (4.0 * self.M
                                                                           + self.m))))


_DEFAULT = CartPoleParams()


def _accelerations(v, omega, theta, force, p: CartPoleParams, sin, cos):
    """``(dv/dt, domega/dt)``: the equations of motion, on arrays (``sin``, ``cos`` from numpy)
    or on floats (from :mod:`math`); the one statement of the physics."""
    s, c = sin(theta), cos(theta)
    dv = ((4.0 * (force - p.b * v) + 2.0 * p.m * p.l * omega * omega * s
           + 3.0 * p.m * p.g * s * c) / (4.0 * (p.M + p.m) - 3.0 * p.m * c * c))
    return dv, -1.5 * (dv * c + p.g * s) / p.l


def _dynamics_unchecked(x: np.ndarray, u: np.ndarray, p: CartPoleParams) -> np.ndarray:
    v, omega = x[..., 1], x[..., 2]
    dv, domega = _accelerations(v, omega, x[..., 3], u[..., 0], p, np.sin, np.cos)
    out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (4,)))
    out[..., 0] = v
    out[..., 1] = dv
    out[..., 2] = domega
    out[..., 3] = omega
    return out


def _dynamics_single(x: list, u: list, p: CartPoleParams) -> list:
    _, v, omega, theta = x
    dv, domega = _accelerations(v, omega, theta, u[0], p, math.sin, math.cos)
    return [v, dv, domega, omega]


def cartpole_dynamics(x, u, params: CartPoleParams | None = None) -> np.ndarray:
    """Time derivative ``dx/dt [..., 4]`` of ``x [..., 4]`` = ``[p, v, omega, theta]`` under the
    force ``u`` (``[..., 1]``, ``[...]`` or a scalar; not clipped: this is the physics, the env
    clips). Pure, vectorised over leading dimensions."""
    p = check_params(params, CartPoleParams, _DEFAULT)
    x, u = check_state_action(x, u, 4, 1, CARTPOLE_STATE_NAMES)
    return _dynamics_unchecked(x, u, p)


def cartpole_step(x, u, dt: float, params: CartPoleParams | None = None, *,
                  rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                  method: str = DEFAULT_METHOD) -> np.ndarray:
    """States ``[..., 4]`` after ``dt`` s with the force held constant (zero-order hold), all
    states in one ``solve_ivp`` call (see ``envs._ode_env.integrate_zoh``)."""
    p = check_params(params, CartPoleParams, _DEFAULT)
    x, u = check_state_action(x, u, 4, 1, CARTPOLE_STATE_NAMES)
    return integrate_zoh(lambda y, w: _dynamics_unchecked(y, w, p), x, u, dt, rtol=rtol,
                         atol=atol, method=method,
                         single=lambda y, w: _dynamics_single(y, w, p))


def cartpole_energy(x, params: CartPoleParams | None = None) -> np.ndarray:
    """Mechanical energy ``[...]`` (J), zero at rest hanging down: ``(M + m) v^2 / 2 + m l v
    omega cos(theta) / 2 + m l^2 omega^2 / 6 + m g l (1 - cos(theta)) / 2``. Conserved when
    ``b = 0`` and ``F = 0``."""
    p = check_params(params, CartPoleParams, _DEFAULT)
    x = check_state(x, 4, CARTPOLE_STATE_NAMES)
    v, omega, theta = x[..., 1], x[..., 2], x[..., 3]
    return (0.5 * (p.M + p.m) * v**2 + 0.5 * p.m * p.l * v * omega * np.cos(theta)
            + p.m * p.l**2 * omega**2 / 6.0 + 0.5 * p.m * p.g * p.l * (1.0 - np.cos(theta)))


def cartpole_momentum(x, params: CartPoleParams | None = None) -> np.ndarray:
    """Horizontal momentum ``(M + m) v + m l omega cos(theta) / 2`` ``[...]`` (conserved when
    ``b = 0`` and ``F = 0``)."""
    p = check_params(params, CartPoleParams, _DEFAULT)
    x = check_state(x, 4, CARTPOLE_STATE_NAMES)
    return (p.M + p.m) * x[..., 1] + 0.5 * p.m * p.l * x[..., 2] * np.cos(x[..., 3])


def cartpole_tip(x, params: CartPoleParams | None = None) -> np.ndarray:
    """Pole tip ``(p + l sin(theta), -l cos(theta))`` ``[..., 2]`` (m, y up, rail at y=0)."""
    p = check_params(params, CartPoleParams, _DEFAULT)
    x = check_state(x, 4, CARTPOLE_STATE_NAMES)
    return np.stack([x[..., 0] + p.l * np.sin(x[..., 3]), -p.l * np.cos(x[..., 3])], axis=-1)


def cartpole_tip_distance(x, params: CartPoleParams | None = None) -> np.ndarray:
    """Distance ``[...]`` of the tip from its goal ``(0, l)``, upright above the cart's rest
    point: ``sqrt((p + l sin(theta))^2 + l^2 (1 + cos(theta))^2)``."""
    p = check_params(params, CartPoleParams, _DEFAULT)
    return np.linalg.norm(cartpole_tip(x, p) - np.array([0.0, p.l]), axis=-1)


class CartPoleSwingUpEnv(ODEEnv):
    """
    ## Description

    PILCO's cart-pole swing-up: a cart (0.5 kg, friction 0.1 N s/m) on a rail carries a pole
    (a uniform rod, 0.5 kg, 0.5 m) on a free joint; the force on the cart must swing the pole
    up from hanging down and balance it upright with the cart back at `p = 0`:

        dv/dt     = (4 F - 4 b v + 2 m l omega^2 sin th + 3 m g sin th cos th)
                    / (4 (M + m) - 3 m cos^2 th)
        domega/dt = -3 (dv/dt cos th + g sin th) / (2 l),   dp/dt = v,  dth/dt = omega

    Each step holds the force for `dt` = 0.1 s (zero-order hold) and integrates with
    `scipy.integrate.solve_ivp` (DOP853, `rtol=1e-10`, `atol=1e-12`); the pure dynamics are
    `cartpole_dynamics` / `cartpole_step`.

    ## Action Space

    `Box(-10, 10, (1,), float32)`: the force (N) on the cart. Actions outside the box are
    clipped; another shape (a 0-d scalar is accepted) or NaN/inf raises `ValueError`.

    ## Observation Space

    `Box(-inf, inf, (4,), float64)`: `[p, v, omega, theta]` (m, m/s, rad/s, rad; the angle is
    anti-clockwise from hanging down and not wrapped) **plus measurement noise**: each
    observation is the true state plus `N(0, obs_noise_std^2 I)`, `obs_noise_std = 0.01` by
    default as in PILCO's scenario (`plant.noise`); `obs_noise_std=0` observes the state
    exactly. The true state is in `info["state"]` and drives the dynamics and the reward.

    ## Rewards

    `reward = -cost(x_{t+1})` of the true state reached, `cost = 1 - exp(-d^2 / (2 a^2))`,
    `a = cost_width = 0.25`, `d` the distance of the pole tip `(p + l sin th, -l cos th)` from
    `(0, l)` (upright above the cart's rest point). `info`: `cost`, `tip_distance`, `action`
    (applied, clipped), `state`.

    ## Starting State

    `x0 ~ N(0, 0.1^2 I)` (hanging down at rest, std 0.1 in every coordinate), drawn from
    `self.np_random`; `reset(options={"initial_mean": ..., "initial_cov": ...})` overrides
    either for one episode.

    ## Episode End

    Never terminates; truncated by `TimeLimit` after 40 steps (4 s).

    ## Task spec and success

    `env.unwrapped.task_spec` (a `pilco_agent.task.TaskSpec`): `dt`, `angle_dims=(3,)`, the
    start distribution, the saturating cost above (`weights` on the features
    `[p, v, omega, th, sin th, cos th]`), horizon 40, `agent_defaults` of the reference (1 random
    trial, 15 iterations, RBF policy with 10 bases, `dynamics="sparse-gp"`: the reference's
    `gp1d` with 300 shared pseudo-inputs, the exact GP until the data outgrow them) but one:
    a fresh policy draws half its centres from the start distribution (as the reference's
    `settings_cp.m` draws all of them) and half around the upright target
    (`policy_centres="start+target"`). With every centre at the hanging start, runs got stuck
    swinging the pole up and letting it fall (the policy had no basis function where it must
    balance; seeds 0-2: 2 of 3 solved within 15 iterations), while with half of them at the
    target tuning seeds 0-7 all solved (`benchmarks/results/cartpole_centres_tuning.txt`).
    **Success**: the tip within **0.1 m** (a fifth of the pole's length, as the pendulum's
    0.2 m of 1 m) of `(0, l)` for the last 1 s of the episode.

    ## Arguments

    `gymnasium.make("pilco/CartPoleSwingUp-v0", M=0.5, m=0.5, l=0.5, b=0.1, g=9.82, dt=0.1,
    u_max=10, initial_mean=None, initial_cov=None, cost_width=0.25, obs_noise_std=0.01,
    render_mode=None, rtol=1e-10, atol=1e-12)`; other keywords raise `TypeError`.
    `render_mode="rgb_array"`: a 256x256x3 `uint8` picture drawn with numpy.

    ## Version History

    * v0: initial version (PILCO's `cartPole` scenario).
    """

    params_class = CartPoleParams
    state_names = CARTPOLE_STATE_NAMES
    action_names = ("force",)
    angle_dims = (3,)
    default_dt = 0.1
    horizon_seconds = 4.0
    default_u_max = 10.0
    default_initial_mean = (0.0, 0.0, 0.0, 0.0)
    default_initial_std = (0.1, 0.1, 0.1, 0.1)
    default_cost_width = 0.25
    target = (0.0, 0.0, 0.0, float(np.pi))
    goal_description = "upright above the cart's rest point"
    agent_defaults = {"n_random_trials": 1, "horizon_extension": 0.0, "n_iterations": 15,  # noqa: RUF012
                      "dynamics": "sparse-gp", "policy_kwargs": {"n_basis": 10},
                      "policy_centres": "start+target"}
    tip_distance_fn = staticmethod(cartpole_tip_distance)

    def _derivative_batch(self, x, u):
        return _dynamics_unchecked(x, u, self.params)

    def _derivative_single(self, x, u):
        return _dynamics_single(x, u, self.params)

    @property
    def pendulum_length(self) -> float:
        return self.params.l

    def _cost_projection(self):
        # features z = [p, v, omega, th, sin th, cos th]; target th = pi: sin 0, cos -1
        length = self.params.l
        A = np.array([[1.0, 0.0, 0.0, 0.0, length, 0.0],
                      [0.0, 0.0, 0.0, 0.0, 0.0, length]])
        return A, np.array([0.0, 0.0, 0.0, np.pi, 0.0, -1.0])

    def _draw(self, canvas: Canvas, x, action_fraction):
        length = self.params.l
        ppm = 0.25 * canvas.n / length
        draw_chain(canvas, [x[3]], [length], action_fraction, ppm=ppm,
                   base_row=0.55 * canvas.n, cart_position=float(x[0]), goal=(0.0, length))
