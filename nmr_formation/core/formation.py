"""Leader-follower separation-bearing (L-psi) formation control (paper section 4, corrected).

Geometry.  Follower j with parent i controls its offset point P_j = p_j + d h(th_j) (d ahead of the axle,
h(a) = (cos a, sin a)).  The desired offset point is P_j^d = p_i + L h(th_i + psi), psi counter-clockwise
from the parent's heading (240 deg = right-rear, 120 deg = left-rear), and th_j^d = th_i.
Error in the follower frame (paper Eq. 33 with the errata of docs/control.md):
    r = P_j^d - P_j,  [ex, ey] = R(-th_j) r,  eth = wrap(th_i - th_j)
    e' = F(v_i, w_i, eth) + G(e) u + eta,   u = (v_j, w_j)
    F = [v_i cos eth - L w_i sin(psi + eth),  v_i sin eth + L w_i cos(psi + eth)]
    G = [[-1, ey], [0, -(ex + d)]],  det G = ex + d  (singular at ex = -d; the paper's Remark 4 is wrong)

Laws (select with `law`):
* `ism` - the paper's integral sliding mode, body frame:  s = e + K z, z' = e, z(0) = -K^-1 e(0) (so s(0) = 0),
  u = -G^-1 rho with rho = F + K e + a sat(s/eps) + q s, giving s' = -a sat(s/eps) - q s + eta.
  -G^-1 = [[1, ey/D], [0, 1/D]], D = ex + d;  w = rho_y D/(D^2 + delta^2) (damped inverse), v = rho_x + ey w.
* `ism_world` - the same surface in the world frame on r, with input matrix [h(th_j), d h_perp(th_j)] whose
  determinant is d > 0: no singularity.
* `desai` - Desai, Ostrowski & Kumar (2001) L-psi input-output linearisation, the baseline.
Anti-windup (all ISM laws): while the clipped command differs from the law's, z' = -s/(k tau_aw), which
keeps s near 0 so the ISM resumes without a reaching phase.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .config import rate_setting, setting
from .kinematics import Limits, wrap
from .stabilization import sat

LAWS = ('ism', 'ism_world', 'desai')


@dataclass(frozen=True)
class Geometry:
    separation: float      # L^d [m]
    bearing: float         # psi^d [rad], counter-clockwise from the parent's heading
    offset: float          # d [m], offset point ahead of the axle


@dataclass
class FormationGains:
    k: tuple[float, float] = (8.0, 8.0)   # K = diag(k1, k2) [1/s]
    a: float = 0.11                       # switching gain [m/s], > sup |eta|
    boundary_layer: float = 0.05          # eps [m]
    reaching: float = 20.0                # q [1/s]; 0 is the paper's law
    damping: float = 0.05                 # delta [m] of the damped inverse of G
    anti_windup_tau: float = 0.05         # tau_aw [s]
    desai_k: tuple[float, float] = (8.0, 8.0)   # (k_L, k_psi) for the baseline


@dataclass(frozen=True)
class ControllerConfig:
    """controller: the follower's law, its offset point, gains (defaults: `FormationGains`) and rate."""
    type: str = setting('ism', 'formation law', ros='law', choices=LAWS)
    offset: float = setting(0.6, 'offset d of the controlled point ahead of the axle [m]', ros=None, min=1e-6)
    k: tuple[float, float] = setting(FormationGains.k, 'K = diag(k1, k2) [1/s], both > 0', check='positive',
                                     dynamic=True)
    switching_gain: float = setting(FormationGains.a, 'switching gain a [m/s], > sup |eta|', min=0.0,
                                    dynamic=True)
    boundary_layer: float = setting(FormationGains.boundary_layer, 'boundary layer eps [m]', min=1e-9,
                                    dynamic=True)
    reaching_gain: float = setting(FormationGains.reaching, "reaching gain q [1/s]; 0 = the paper's law",
                                   min=0.0, dynamic=True)
    damping: float = setting(FormationGains.damping, 'delta [m] of the damped inverse of G', min=0.0,
                             dynamic=True)
    anti_windup_tau: float = setting(FormationGains.anti_windup_tau, 'anti-windup time constant [s]',
                                     min=1e-9, dynamic=True)
    desai_k: tuple[float, float] = setting(FormationGains.desai_k, '(k_L, k_psi) of the desai baseline [1/s], '
                                           'both > 0', check='positive', dynamic=True)
    rate: float = rate_setting()

    @property
    def gains(self) -> FormationGains:
        return FormationGains(k=self.k, a=self.switching_gain, boundary_layer=self.boundary_layer,
                              reaching=self.reaching_gain, damping=self.damping,
                              anti_windup_tau=self.anti_windup_tau, desai_k=self.desai_k)


@dataclass(frozen=True)
class FormationOutput:
    v: float
    w: float
    error: tuple[float, float, float]     # (ex, ey, eth)
    sliding: tuple[float, float]          # (s_x, s_y); zeros for the desai baseline
    saturated: bool


def check_gains(gains: FormationGains) -> None:
    """ValueError if the gains cannot run the laws: K and the desai gains must be > 0 (z = -K^-1 e(0))."""
    if any(not (k > 0.0) for k in (*gains.k, *gains.desai_k)):
        raise ValueError(f'gains k = {list(gains.k)}, desai_k = {list(gains.desai_k)}: must be > 0')


def desired_offset_point(pose_i, geom: Geometry) -> tuple[float, float]:
    """P_j^d = p_i + L h(th_i + psi): the slot of a follower whose parent is at pose_i."""
    xi, yi, thi = pose_i
    a = thi + geom.bearing
    return xi + geom.separation * math.cos(a), yi + geom.separation * math.sin(a)


def desired_pose(pose_i, geom: Geometry, heading: float | None = None) -> tuple[float, float, float]:
    """The follower pose with heading `heading` (default the parent's, th_j^d) whose offset point is on the
    slot: with the follower's own heading, the pose at which (ex, ey) = 0."""
    px, py = desired_offset_point(pose_i, geom)
    th = pose_i[2] if heading is None else heading
    return px - geom.offset * math.cos(th), py - geom.offset * math.sin(th), th


def offset_point_error(pose_j, pose_i, geom: Geometry) -> tuple[float, float, float]:
    """(ex, ey, eth) of follower pose_j w.r.t. parent pose_i; |(ex, ey)| = |P_j^d - P_j|."""
    xj, yj, thj = pose_j
    thi = pose_i[2]
    sx, sy = desired_offset_point(pose_i, geom)
    rx = sx - xj - geom.offset * math.cos(thj)
    ry = sy - yj - geom.offset * math.sin(thj)
    c, s = math.cos(thj), math.sin(thj)
    return c * rx + s * ry, -s * rx + c * ry, wrap(thi - thj)


def parent_term(v_i: float, w_i: float, eth: float, geom: Geometry) -> tuple[float, float]:
    """F(v_i, w_i, eth): the parent's motion as seen in the follower's error (Eq. 38 with its '+')."""
    L, psi = geom.separation, geom.bearing
    return (v_i * math.cos(eth) - L * w_i * math.sin(psi + eth),
            v_i * math.sin(eth) + L * w_i * math.cos(psi + eth))


def input_term(error, v_j: float, w_j: float, geom: Geometry) -> tuple[float, float]:
    """G(e) u, the follower's own input as it enters e' (used by the extended observer)."""
    ex, ey, _ = error
    return -v_j + ey * w_j, -(ex + geom.offset) * w_j


class FormationController:
    """One follower's formation law with its integral state.  `update` once per control sample.

    Give the parent's velocity `parent_velocity = (v_i, w_i)` (state feedback, or the parent-velocity
    observer), or `lumped = (sx, sy)`, an estimate of F + eta (the extended observer; `ism` law only).
    """

    def __init__(self, geometry: Geometry, gains: FormationGains | None = None, law: str = 'ism',
                 limits: Limits = Limits()):
        if law not in LAWS:
            raise ValueError(f"law '{law}' is not one of {', '.join(LAWS)}")
        self.geom, self.g, self.law, self.limits = geometry, gains or FormationGains(), law, limits
        check_gains(self.g)
        self.z: list[float] | None = None

    def set_gains(self, gains: FormationGains) -> None:
        """New gains from the next update on, keeping the integral state: z is rescaled so that the
        sliding variable s = e + K z stays where it is (no jump of s, hence of the command, from a new K)."""
        check_gains(gains)
        if self.z is not None:
            self.z = [z * k_old / k_new for z, k_old, k_new in zip(self.z, self.g.k, gains.k)]
        self.g = gains

    def reset(self) -> None:
        self.z = None

    def update(self, own_pose, parent_pose, dt: float, parent_velocity=None, lumped=None) -> FormationOutput:
        e = offset_point_error(own_pose, parent_pose, self.geom)
        if self.law == 'desai':
            v, w = self._desai(own_pose, parent_pose, parent_velocity)
            vc, wc, clipped = self.limits.clip(v, w)
            return FormationOutput(vc, wc, e, (0.0, 0.0), clipped)
        if self.law == 'ism':
            if lumped is not None:
                F = lumped
            else:
                F = parent_term(parent_velocity[0], parent_velocity[1], e[2], self.geom)
            err = (e[0], e[1])
        else:
            if lumped is not None:
                raise ValueError("the extended observer's estimate is in the body frame: use law 'ism'")
            err = self._world_error(own_pose, parent_pose)
            F = None
        k1, k2 = self.g.k
        if self.z is None:                                   # ISM initialisation: s(0) = 0
            self.z = [-err[0] / k1, -err[1] / k2]
        s = (err[0] + k1 * self.z[0], err[1] + k2 * self.z[1])
        if self.law == 'ism':
            v, w = self._ism_body(e, F, s)
        else:
            v, w = self._ism_world(own_pose, parent_pose, parent_velocity, err, s)
        vc, wc, clipped = self.limits.clip(v, w)
        if clipped:                                          # anti-windup: pull s back to 0
            tau = self.g.anti_windup_tau
            self.z[0] += dt * (-s[0] / (k1 * tau))
            self.z[1] += dt * (-s[1] / (k2 * tau))
        else:
            self.z[0] += dt * err[0]
            self.z[1] += dt * err[1]
        return FormationOutput(vc, wc, e, s, clipped)

    # -- the laws ----------------------------------------------------------------------------------------
    def _rho(self, err, F, s) -> tuple[float, float]:
        g = self.g
        eps = g.boundary_layer
        return (F[0] + g.k[0] * err[0] + g.a * sat(s[0] / eps) + g.reaching * s[0],
                F[1] + g.k[1] * err[1] + g.a * sat(s[1] / eps) + g.reaching * s[1])

    def _ism_body(self, e, F, s) -> tuple[float, float]:
        rho_x, rho_y = self._rho(e, F, s)
        D = e[0] + self.geom.offset
        delta = self.g.damping
        w = rho_y * D / (D * D + delta * delta)
        return rho_x + e[1] * w, w

    def _world_error(self, own_pose, parent_pose) -> tuple[float, float]:
        xj, yj, thj = own_pose
        xi, yi, thi = parent_pose
        a = thi + self.geom.bearing
        return (xi + self.geom.separation * math.cos(a) - xj - self.geom.offset * math.cos(thj),
                yi + self.geom.separation * math.sin(a) - yj - self.geom.offset * math.sin(thj))

    def _ism_world(self, own_pose, parent_pose, parent_velocity, r, s) -> tuple[float, float]:
        v_i, w_i = parent_velocity
        thi, thj = parent_pose[2], own_pose[2]
        L, psi = self.geom.separation, self.geom.bearing
        pd = (v_i * math.cos(thi) - L * w_i * math.sin(thi + psi),
              v_i * math.sin(thi) + L * w_i * math.cos(thi + psi))
        qx, qy = self._rho(r, pd, s)
        c, sn = math.cos(thj), math.sin(thj)
        return c * qx + sn * qy, (-sn * qx + c * qy) / self.geom.offset

    def _desai(self, own_pose, parent_pose, parent_velocity) -> tuple[float, float]:
        v_i, w_i = parent_velocity
        xj, yj, thj = own_pose
        xi, yi, thi = parent_pose
        d = self.geom.offset
        px, py = xj + d * math.cos(thj) - xi, yj + d * math.sin(thj) - yi
        L = math.hypot(px, py)
        psi = wrap(math.atan2(py, px) - thi)
        gamma = thi + psi - thj
        kL, kpsi = self.g.desai_k
        rho1 = kL * (self.geom.separation - L) + v_i * math.cos(psi)
        rho2 = kpsi * wrap(self.geom.bearing - psi) + w_i - v_i * math.sin(psi) / max(L, 1e-6)
        v = math.cos(gamma) * rho1 - L * math.sin(gamma) * rho2
        w = (math.sin(gamma) * rho1 + L * math.cos(gamma) * rho2) / d
        return v, w
