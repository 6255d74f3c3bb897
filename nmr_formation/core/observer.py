"""High-gain observers for output feedback from position-only measurements (paper section 5, redone).

The paper's Eq. 48 copies the error model, uses exactly the parent velocities that are not measured, and
corrects a measured signal: it estimates nothing.  Two Khalil-style observers replace it
(docs/control.md section 4):

* `ParentVelocityObserver` (HGO-A): a second-order HGO per measured parent coordinate q in {x_i, y_i, th_i}
  (th unwrapped),  q^' = p^ + (a1/eps)(q - q^),  p^' = (a2/eps^2)(q - q^);  then
  v_i^ = sat(p^_x cos th_i + p^_y sin th_i),  w_i^ = sat(p^_th).
* `ExtendedErrorObserver` (HGO-B, Freidovich-Khalil): per error channel k in {x, y}, the lumped unknown
  sigma = F(v_i, w_i, eth) + eta is an extended state,
  e^' = sigma^ + (G u)_k + (a1/eps)(e - e^),  sigma^' = (a2/eps^2)(e - e^).  Needs only poses and the
  follower's own applied input.

Discretisation.  Each channel is the linear system x' = M x + l y(t) + b_in b, M = [[-a1/eps, 1],
[-a2/eps^2, 0]], l = (a1/eps, a2/eps^2), b_in = (1, 0).  Between samples t_{k-1}, t_k (period T) the known
input b is held and the measurement is interpolated linearly (first-order hold) from y_{k-1} to y_k, so a
ramp is reproduced exactly and the velocity estimate has no sampling bias (with a zero-order hold it is
biased by ~2 % at T = eps/2).  With the double pole (a1, a2) = (2, 1), M = -I/eps + N with N nilpotent
(N^2 = 0), so with lam = 1/eps and E = e^{-lam T} the exact map is
    Phi = E (I + N T),    Psi = int_0^T e^{M s} ds = c0 I + c1 N,    Xi = int_0^T e^{M s} s ds = c1 I + c2 N,
    c0 = (1 - E)/lam,  c1 = (1 - E (1 + lam T))/lam^2,  c2 = (2 - E (lam^2 T^2 + 2 lam T + 2))/lam^3,
    x_k = Phi x_{k-1} + Psi (l y_k + b_in b) - Xi l (y_k - y_{k-1})/T.
(The last term is the first-order hold: y(t_k - s) = y_k - (y_k - y_{k-1}) s/T.)  The eigenvalue E lies
in (0, 1) for every T > 0 and eps > 0, so the observer is stable at any rate a node runs at (forward Euler
would need T < eps).  Initialisation q^(0) = q(0), p^(0) = 0 avoids peaking.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .config import setting

OBSERVERS = ('extended', 'parent_velocity')


@dataclass(frozen=True)
class ObserverConfig:
    """observer: which observer output feedback uses, its time scale and the bound of its estimates."""
    type: str = setting('extended', "extended: lumped term of the error (HGO-B); parent_velocity: the parent's "
                        'v, w (HGO-A)', ros='observer_type', choices=OBSERVERS)
    epsilon: float = setting(0.01, 'observer time scale eps [s] (poles at -1/eps)', min=1e-6, dynamic=True)
    estimate_bound: float | None = setting(None, 'saturation of every estimate; unset: from the limits '
                                           '(`observer_bounds`)', ros=None, check='positive')


def observer_bounds(observer: ObserverConfig, limits) -> tuple[float, float, float]:
    """(v, w, sigma) saturation of the observers' estimates: `observer.estimate_bound` when set, else 1.2 x
    the actuator limits (`kinematics.Limits`) when there are any."""
    bound = observer.estimate_bound
    v_b = bound or (1.2 * limits.v_max if math.isfinite(limits.v_max) else 100.0)
    w_b = bound or (1.2 * limits.w_max if math.isfinite(limits.w_max) else 100.0)
    if bound:
        s_b = bound
    elif limits.active and math.isfinite(limits.v_max) and math.isfinite(limits.w_max):
        s_b = 1.2 * (limits.v_max + 2 * limits.w_max) + 0.05
    else:
        s_b = 300.0
    return v_b, w_b, s_b


def _clip(x: float, bound: float) -> float:
    return -bound if x < -bound else (bound if x > bound else x)


class DiscreteHGO:
    """One channel of a second-order high-gain observer with poles (s + 1/eps)^2, exactly discretised."""

    def __init__(self, eps: float):
        self.set_epsilon(eps)
        self.q_hat = 0.0
        self.p_hat = 0.0
        self._y_prev = 0.0
        self._T = None

    def set_epsilon(self, eps: float) -> None:
        """A new time scale from the next update on; the estimate (q^, p^) is kept."""
        if not eps > 0:
            raise ValueError('observer eps must be > 0')
        self.eps = eps
        self._T = None                        # the coefficients depend on eps

    def reset(self, y0: float) -> None:
        self.q_hat, self.p_hat, self._y_prev = y0, 0.0, y0

    def _coefficients(self, T: float):
        lam = 1.0 / self.eps
        E = math.exp(-T * lam)
        c0 = (1 - E) / lam
        c1 = (1 - E * (1 + lam * T)) / lam ** 2
        c2 = (2 - E * (lam * lam * T * T + 2 * lam * T + 2)) / lam ** 3

        def combo(a, b):                      # a I + b N, N = [[-lam, 1], [-lam^2, lam]]
            return (a - b * lam, b, -b * lam * lam, a + b * lam)
        return combo(E, E * T), combo(c0, c1), combo(c1, c2), (2.0 * lam, lam * lam)

    def update(self, y: float, T: float, known_input: float = 0.0) -> tuple[float, float]:
        """Advance by T to the sample y (first-order hold from the previous one), with the known input b
        held and entering q^'; returns (q^, p^)."""
        if T != self._T:
            self._coef, self._T = self._coefficients(T), T
        self.q_hat, self.p_hat = hgo_step(self._coef, self.q_hat, self.p_hat, self._y_prev, y, T, known_input)
        self._y_prev = y
        return self.q_hat, self.p_hat


def hgo_step(coef, q, p, y_prev, y, T: float, known_input=0.0):
    """One exact-discretisation step of the HGO (DiscreteHGO's coefficients `coef` for T): the estimate
    (q, p) at the previous sample y_prev advanced by T to the sample y, first-order hold between them, the
    known input held.  Floats or numpy arrays alike (core.fleet runs every follower's channel at once)."""
    (f11, f12, f21, f22), (g11, g12, g21, g22), (h11, h12, h21, h22), (l1, l2) = coef
    u1, u2 = l1 * y + known_input, l2 * y
    slope = (y - y_prev) / T
    r1, r2 = l1 * slope, l2 * slope
    return (f11 * q + f12 * p + g11 * u1 + g12 * u2 - (h11 * r1 + h12 * r2),
            f21 * q + f22 * p + g21 * u1 + g22 * u2 - (h21 * r1 + h22 * r2))


class ParentVelocityObserver:
    """HGO-A: estimates the parent's (v_i, w_i) from its measured pose alone."""

    def __init__(self, eps: float = 0.01, v_bound: float = 100.0, w_bound: float = 100.0):
        self.channels = [DiscreteHGO(eps) for _ in range(3)]
        self.v_bound, self.w_bound = v_bound, w_bound
        self._th_unwrapped = None
        self.initialized = False

    def set_epsilon(self, eps: float) -> None:
        for ch in self.channels:
            ch.set_epsilon(eps)

    def _unwrap(self, th: float) -> float:
        if self._th_unwrapped is None:
            self._th_unwrapped = th
        else:
            self._th_unwrapped += math.remainder(th - self._th_unwrapped, 2 * math.pi)
        return self._th_unwrapped

    def update(self, parent_pose, T: float) -> tuple[float, float]:
        x, y, th = parent_pose
        thu = self._unwrap(th)
        if not self.initialized:
            for ch, q in zip(self.channels, (x, y, thu)):
                ch.reset(q)
            self.initialized = True
            return 0.0, 0.0
        _, px = self.channels[0].update(x, T)
        _, py = self.channels[1].update(y, T)
        _, pth = self.channels[2].update(thu, T)
        v = px * math.cos(th) + py * math.sin(th)
        return _clip(v, self.v_bound), _clip(pth, self.w_bound)


class ExtendedErrorObserver:
    """HGO-B: estimates sigma = F + eta in e' = sigma + G(e) u from the measured error and own input."""

    def __init__(self, eps: float = 0.01, bound: float = 300.0):
        self.channels = [DiscreteHGO(eps), DiscreteHGO(eps)]
        self.bound = bound
        self.initialized = False

    def set_epsilon(self, eps: float) -> None:
        for ch in self.channels:
            ch.set_epsilon(eps)

    def update(self, error, known_input, T: float) -> tuple[float, float]:
        """error = (ex, ey, ...) measured now; known_input = G(e) u applied over the last interval."""
        if not self.initialized:
            self.channels[0].reset(error[0])
            self.channels[1].reset(error[1])
            self.initialized = True
            return 0.0, 0.0
        _, sx = self.channels[0].update(error[0], T, known_input[0])
        _, sy = self.channels[1].update(error[1], T, known_input[1])
        return _clip(sx, self.bound), _clip(sy, self.bound)
