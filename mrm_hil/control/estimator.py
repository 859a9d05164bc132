"""Torque-sensorless estimation: joint torque (eq. 13), the offline database, interaction force.

Pure computation, no I/O, no time reads; plain floats on the per-cycle path.

Per cycle (METHOD.md 4.1-4.4)
------------------------------
1. :class:`TorqueEstimator` - tau_f_hat_i from the measured torsion by eq. 13
   (:func:`mrm_hil.model.compliance.estimate_torque_eq13`). **tau_w choice:** the wave-generator
   torque is taken as the previous cycle's estimate divided by gamma (eq. 2, tau_w = tau_f/gamma),
   not from the last command minus friction (eq. 3): the command carries the rotor's inertial
   torque and the (uncertain, stick-slip) friction, the previous estimate does not. eq. 13 is then
   a fixed-point iteration on tau_w whose contraction factor is the wave generator's share of the
   compliance (~10 % at low torque, less at high torque), so the one-cycle lag costs
   ~0.1 x the per-cycle torque change; ``iterations=2`` repeats eq. 13 within the cycle with the
   fresh tau_w and removes most of it (one extra tan and exp per joint).
2. :class:`~mrm_hil.control.torque_table.TorqueDatabase` (torque_table.py) - tau_db(q, sgn q_d): the static drive torque recorded by a calibration
   run in position control without a human, on a grid over the joint ranges, one table per
   direction of the joint's own velocity (link friction and the estimator's hysteresis bias
   differ with the direction), blended linearly across |q_d| < ``blend_velocity_rad_s`` so that a
   reversal does not step. Multilinear interpolation in q (n = 1..3). The recorded torques have
   the model inertial torque M(q) q_dd + C(q, q_d) q_d removed before they are binned (METHOD.md
   9.4), so the table is static; serializable (npz bytes) with the profile hash it belongs to.
3. Interaction torque, consistent sign convention (METHOD.md 1 and 4.3)::

       M q_dd + C q_d + g + f_l = tau_f + J^T f_h
       tau_ext = tau_db(q, q_d) - (tau_f_hat - M(q) q_hat_dd - C(q, q_d) q_d)  (= J^T f_h)

   i.e. the model's inertial and velocity-product torques are subtracted from the drive torque
   before it is compared with the static table: they *add* to tau_db - tau_f_hat. q_hat_dd is
   the reference acceleration (noise-free, METHOD.md 9.4), q_d the filtered link velocity.
4. Interaction force f_ext = J^-T tau_ext by damped least squares
   (:func:`mrm_hil.model.kinematics.dls_solve_transpose`, damping faded in near singularities).

Offline
-------
:class:`~mrm_hil.control.stiffness.StiffnessIdentifier` (stiffness.py) fits the drive's low-torque stiffness per joint (and c_f when the
torque range resolves it) and the motor-to-link offset error from static holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.control.torque_table import TorqueDatabase

__all__ = [
    "InverseDynamics",
    "TorqueEstimator",
    "InteractionEstimate",
    "InteractionEstimator",
    "interaction_torque",
    "interaction_force",
]



# =============================================================================== model torque


class InverseDynamics:
    """tau = M(q) q_dd + C(q, q_d) q_d for the planar arm (gravity excluded), one recursive pass.

    Not in mrm_hil.model.kinematics (which gives M and C q_d separately, ~8 us together for two
    joints); this computes the same sum over the same mass points (uniform rods about their
    centre, tip point masses) from the absolute accelerations of the points, ~3x faster:
    tau_j = sum_{b on links >= j} m_b (P_b - p_j) x a_b + sum_{links i >= j} I_i alpha_i.
    Checked against kinematics.mass_matrix/coriolis_times_qd in tests/test_estimator.py.
    """

    __slots__ = ("n", "_links")

    def __init__(self, geometry: ArmGeometry):
        self.n = geometry.n
        links = []
        for i in range(self.n):
            l = geometry.link_length_m[i]
            m_rod = geometry.link_mass_kg[i]
            links.append((l, m_rod, 0.5 * l, m_rod * l * l / 12.0, geometry.tip_mass_kg[i]))
        self._links = tuple(links)

    def __call__(self, q: Sequence[float], qd: Sequence[float], qdd: Sequence[float]) -> tuple[float, ...]:
        n = self.n
        if n == 2:
            return self._two_links(q, qd, qdd)
        if n == 3:
            return self._three_links(q, qd, qdd)
        return self._general(q, qd, qdd)

    def _general(self, q: Sequence[float], qd: Sequence[float], qdd: Sequence[float]) -> tuple[float, ...]:
        n = self.n
        cos = math.cos
        sin = math.sin
        a = 0.0
        w = 0.0
        al = 0.0
        px = py = 0.0  # joint position
        ax = ay = 0.0  # joint acceleration
        # per mass point: (link, x, y, ax, ay, m); per link: I*alpha
        pts = []
        rot = []
        jx = []
        jy = []
        for i in range(n):
            l, m_rod, h, inertia, m_tip = self._links[i]
            a += q[i]
            w += qd[i]
            al += qdd[i]
            c = cos(a)
            s = sin(a)
            # d2/dt2 of r*(c, s) with r fixed: r*(alpha*(-s, c) - w^2*(c, s))
            ex = -al * s - w * w * c
            ey = al * c - w * w * s
            jx.append(px)
            jy.append(py)
            if m_rod > 0.0:
                pts.append((i, px + h * c, py + h * s, ax + h * ex, ay + h * ey, m_rod))
            rot.append(inertia * al)
            px += l * c
            py += l * s
            ax += l * ex
            ay += l * ey
            if m_tip > 0.0:
                pts.append((i, px, py, ax, ay, m_tip))
        out = [0.0] * n
        for j in range(n):
            xj = jx[j]
            yj = jy[j]
            t = 0.0
            for (i, x, y, bx, by, mb) in pts:
                if i >= j:
                    t += mb * ((x - xj) * by - (y - yj) * bx)
            for i in range(j, n):
                t += rot[i]
            out[j] = t
        return tuple(out)

    def _three_links(self, q, qd, qdd) -> tuple[float, float, float]:
        """The general pass written out for 3 links (the per-cycle case of mrm3, ~2x faster), the
        same operations in the same order; a point of zero mass adds an exact 0.0 here."""
        (l0, m0, h0, i0, tip0), (l1, m1, h1, i1, tip1), (l2, m2, h2, i2, tip2) = self._links
        cos = math.cos
        sin = math.sin
        # link 0 (joint 0 at the origin, at rest): rod point r0, its tip = joint 1 at p1
        a = 0.0 + q[0]
        w = 0.0 + qd[0]
        al = 0.0 + qdd[0]
        c = cos(a)
        s = sin(a)
        ex = -al * s - w * w * c
        ey = al * c - w * w * s
        r0x, r0y, r0ax, r0ay = 0.0 + h0 * c, 0.0 + h0 * s, 0.0 + h0 * ex, 0.0 + h0 * ey
        rot0 = i0 * al
        p1x, p1y, a1x, a1y = 0.0 + l0 * c, 0.0 + l0 * s, 0.0 + l0 * ex, 0.0 + l0 * ey
        # link 1
        a += q[1]
        w += qd[1]
        al += qdd[1]
        c = cos(a)
        s = sin(a)
        ex = -al * s - w * w * c
        ey = al * c - w * w * s
        r1x, r1y, r1ax, r1ay = p1x + h1 * c, p1y + h1 * s, a1x + h1 * ex, a1y + h1 * ey
        rot1 = i1 * al
        p2x, p2y, a2x, a2y = p1x + l1 * c, p1y + l1 * s, a1x + l1 * ex, a1y + l1 * ey
        # link 2
        a += q[2]
        w += qd[2]
        al += qdd[2]
        c = cos(a)
        s = sin(a)
        ex = -al * s - w * w * c
        ey = al * c - w * w * s
        r2x, r2y, r2ax, r2ay = p2x + h2 * c, p2y + h2 * s, a2x + h2 * ex, a2y + h2 * ey
        rot2 = i2 * al
        p3x, p3y, a3x, a3y = p2x + l2 * c, p2y + l2 * s, a2x + l2 * ex, a2y + l2 * ey
        # tau_j: the points of links >= j about joint j (in the order rod, tip per link), then I*alpha
        t0 = (0.0 + m0 * ((r0x - 0.0) * r0ay - (r0y - 0.0) * r0ax) + tip0 * ((p1x - 0.0) * a1y - (p1y - 0.0) * a1x)
              + m1 * ((r1x - 0.0) * r1ay - (r1y - 0.0) * r1ax) + tip1 * ((p2x - 0.0) * a2y - (p2y - 0.0) * a2x)
              + m2 * ((r2x - 0.0) * r2ay - (r2y - 0.0) * r2ax) + tip2 * ((p3x - 0.0) * a3y - (p3y - 0.0) * a3x)
              + rot0 + rot1 + rot2)
        t1 = (0.0 + m1 * ((r1x - p1x) * r1ay - (r1y - p1y) * r1ax) + tip1 * ((p2x - p1x) * a2y - (p2y - p1y) * a2x)
              + m2 * ((r2x - p1x) * r2ay - (r2y - p1y) * r2ax) + tip2 * ((p3x - p1x) * a3y - (p3y - p1y) * a3x)
              + rot1 + rot2)
        t2 = (0.0 + m2 * ((r2x - p2x) * r2ay - (r2y - p2y) * r2ax) + tip2 * ((p3x - p2x) * a3y - (p3y - p2y) * a3x)
              + rot2)
        return (t0, t1, t2)

    def _two_links(self, q, qd, qdd) -> tuple[float, float]:
        """The general pass above written out for 2 links (the per-cycle case, ~2x faster), with
        the same operations in the same order. A point of zero mass adds an exact 0.0 here
        where the general pass skips it."""
        (l0, m_rod0, h0, inertia0, m_tip0), (l1, m_rod1, h1, inertia1, m_tip1) = self._links
        cos = math.cos
        sin = math.sin
        # link 0 (joint 0 at the origin, at rest)
        a = q[0]
        w = qd[0]
        al = qdd[0]
        c = cos(a)
        s = sin(a)
        ex = -al * s - w * w * c
        ey = al * c - w * w * s
        rod0 = m_rod0 * (h0 * c * (h0 * ey) - h0 * s * (h0 * ex))
        rot0 = inertia0 * al
        px = l0 * c  # joint 1 = tip of link 0: position, acceleration
        py = l0 * s
        ax = l0 * ex
        ay = l0 * ey
        tip0 = m_tip0 * (px * ay - py * ax)
        # link 1
        a += q[1]
        w += qd[1]
        al += qdd[1]
        c = cos(a)
        s = sin(a)
        ex = -al * s - w * w * c
        ey = al * c - w * w * s
        rx = px + h1 * c  # rod centre
        ry = py + h1 * s
        rax = ax + h1 * ex
        ray = ay + h1 * ey
        rot1 = inertia1 * al
        tx = px + l1 * c  # tip
        ty = py + l1 * s
        tax = ax + l1 * ex
        tay = ay + l1 * ey
        tau0 = (rod0 + tip0 + m_rod1 * (rx * ray - ry * rax) + m_tip1 * (tx * tay - ty * tax)) + rot0 + rot1
        tau1 = m_rod1 * ((rx - px) * ray - (ry - py) * rax) + m_tip1 * ((tx - px) * tay - (ty - py) * tax) + rot1
        return (tau0, tau1)


# =============================================================================== eq. 13


class TorqueEstimator:
    """Per-cycle joint-torque estimate tau_f_hat (link side, N*m) from the torsion, eq. 13.

    tau_w (motor side) = previous tau_f_hat / gamma; see the module docstring.
    ``clamped`` holds, after each update, which joints had eq. 13's tan argument clamped.
    ``offsets_rad`` (link side, one per joint, default 0) is subtracted from the measured torsion
    first: the motor-to-link offset error of the homing that the calibration identified
    (StiffnessIdentifier's intercept, mrm_hil/calibration.py).
    """

    __slots__ = ("drives", "n", "iterations", "max_tan_argument_rad", "_eq13", "tau", "clamped", "offsets_rad")

    def __init__(self, drives: Sequence[DriveParams], iterations: int = 1, max_tan_argument_rad: float = 1.5,
                 offsets_rad: Sequence[float] | None = None):
        if iterations < 1:
            raise ValueError("iterations must be >= 1")
        if not 0.0 < max_tan_argument_rad < 0.5 * math.pi:
            raise ValueError("max_tan_argument_rad must lie in (0, pi/2)")
        self.drives = tuple(drives)
        self.n = len(self.drives)
        self.iterations = int(iterations)
        self.max_tan_argument_rad = float(max_tan_argument_rad)
        # per joint: gamma, c_f k_f0, -c_w, gamma c_w k_w0, c_f (eq. 13's constants, see update)
        self._eq13 = tuple(
            (p.gear_ratio, p.c_f_per_nm * p.k_f0_nm_per_rad, -p.c_w_per_nm,
             p.gear_ratio * p.c_w_per_nm * p.k_w0_nm_per_rad, p.c_f_per_nm)
            for p in self.drives
        )
        self.tau = [0.0] * self.n
        self.clamped = (False,) * self.n
        self.offsets_rad = (0.0,) * self.n
        if offsets_rad is not None:
            self.set_offsets(offsets_rad)

    def set_offsets(self, offsets_rad: Sequence[float]) -> None:
        """Torsion offsets (rad, link side) subtracted from every measured torsion."""
        off = tuple(float(v) for v in offsets_rad)
        if len(off) != self.n or not all(math.isfinite(v) for v in off):
            raise ValueError(f"offsets_rad needs {self.n} finite values")
        self.offsets_rad = off

    def reset(self, torsion_rad: Sequence[float] | None = None, tau_f_nm: Sequence[float] | None = None) -> None:
        """Start from given torques, or from the exact static inverse of the given torsion."""
        if tau_f_nm is not None:
            self.tau = [float(t) for t in tau_f_nm]
        elif torsion_rad is not None:
            out = []
            for p, d0, o in zip(self.drives, torsion_rad, self.offsets_rad):
                d = d0 - o
                try:
                    out.append(compliance.torque_from_torsion(p, d))
                except ValueError:
                    out.append(compliance.estimate_torque_eq13(p, d, 0.0, self.max_tan_argument_rad)[0])
            self.tau = out
        else:
            self.tau = [0.0] * self.n
        self.clamped = (False,) * self.n

    def update(self, torsion_rad: Sequence[float]) -> tuple[float, ...]:
        # eq. 13 as compliance.estimate_torque_eq13 computes it (same operations in the same
        # order, so the same bits), written out here with the per-joint constants of __init__:
        # the two function calls per pass and joint cost more than the arithmetic.
        exp = math.exp
        tan = math.tan
        lim = self.max_tan_argument_rad
        passes = self.iterations
        tau = self.tau
        off = self.offsets_rad
        clamped = []
        for i in range(self.n):
            g, ck, neg_cw, wave_den, c_f = self._eq13[i]
            d = torsion_rad[i] - off[i]
            t = tau[i]
            c = False
            for _ in range(passes):
                tw = t / g  # tau_w = previous estimate / gamma (motor side)
                mag = (1.0 - exp(neg_cw * abs(tw))) / wave_den  # wave-generator torsion, link side
                arg = ck * (d - (mag if tw >= 0.0 else -mag))
                if arg > lim:
                    arg = lim
                    c = True
                elif arg < -lim:
                    arg = -lim
                    c = True
                else:
                    c = False
                t = tan(arg) / c_f
            tau[i] = t
            clamped.append(c)
        self.clamped = tuple(clamped)
        return tuple(tau)


# =============================================================================== database


# =============================================================================== interaction


def interaction_torque(
    geometry: ArmGeometry,
    q: Sequence[float],
    qd: Sequence[float],
    tau_f_hat: Sequence[float],
    tau_db: Sequence[float],
    qdd_ref: Sequence[float] | None = None,
) -> tuple[float, ...]:
    """tau_ext = tau_db - (tau_f_hat - M(q) qdd_ref - C(q, qd) qd); qdd_ref None: no model terms."""
    n = len(q)
    if qdd_ref is None:
        return tuple(tau_db[i] - tau_f_hat[i] for i in range(n))
    model = InverseDynamics(geometry)(q, qd, qdd_ref)
    return tuple(tau_db[i] - tau_f_hat[i] + model[i] for i in range(n))


def dls_transpose(jac, tau, damping: float, manipulability_threshold: float = 0.0) -> tuple:
    """kinematics.dls_solve_transpose with closed-form 2 x 2 and 3 x 3 paths (the per-cycle cases
    of the 2- and 3-joint arms: ~1 / ~3 us instead of ~30 / ~20 us); other shapes go to the
    general solver. Same law:
    (J J^T + lam^2 I) f = J tau, lam^2 = damping^2 (1 - (w/w0)^2) below w0, w = sqrt(det J J^T)."""
    if len(jac) == 3 and len(tau) == 3:
        return _dls_transpose_3(jac, tau, damping, manipulability_threshold)
    if len(jac) != 2 or len(tau) != 2:
        return kinematics.dls_solve_transpose(jac, tau, damping, manipulability_threshold)
    (a, b), (c, d) = jac
    t0, t1 = tau
    # J J^T = [[a^2 + b^2, ac + bd], [ac + bd, c^2 + d^2]], det = (ad - bc)^2
    p = a * a + b * b
    r = a * c + b * d
    s = c * c + d * d
    det = p * s - r * r
    lam2 = damping * damping
    if manipulability_threshold > 0.0:
        lam2 = kinematics.dls_damping_sq(det, damping, manipulability_threshold)
    p += lam2
    s += lam2
    det = p * s - r * r
    if det == 0.0:
        return kinematics.dls_solve_transpose(jac, tau, damping, manipulability_threshold)
    h0 = a * t0 + b * t1
    h1 = c * t0 + d * t1
    return ((s * h0 - r * h1) / det, (p * h1 - r * h0) / det)


def _dls_transpose_3(jac, tau, damping: float, manipulability_threshold: float) -> tuple:
    # (J J^T + lam^2 I) f = J tau by the adjugate of the symmetric 3 x 3 matrix; a matrix the
    # adjugate cannot invert reliably (det small against the product of its diagonal) goes to
    # the general solver, whose pivoting does
    (j00, j01, j02), (j10, j11, j12), (j20, j21, j22) = jac
    t0, t1, t2 = tau
    a00 = j00 * j00 + j01 * j01 + j02 * j02
    a01 = j00 * j10 + j01 * j11 + j02 * j12
    a02 = j00 * j20 + j01 * j21 + j02 * j22
    a11 = j10 * j10 + j11 * j11 + j12 * j12
    a12 = j10 * j20 + j11 * j21 + j12 * j22
    a22 = j20 * j20 + j21 * j21 + j22 * j22
    lam2 = damping * damping
    if manipulability_threshold > 0.0:
        det = (a00 * (a11 * a22 - a12 * a12) - a01 * (a01 * a22 - a12 * a02)
               + a02 * (a01 * a12 - a11 * a02))
        lam2 = kinematics.dls_damping_sq(det, damping, manipulability_threshold)
    a00 += lam2
    a11 += lam2
    a22 += lam2
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    if not det > 1e-12 * a00 * a11 * a22:
        return kinematics.dls_solve_transpose(jac, tau, damping, manipulability_threshold)
    h0 = j00 * t0 + j01 * t1 + j02 * t2
    h1 = j10 * t0 + j11 * t1 + j12 * t2
    h2 = j20 * t0 + j21 * t1 + j22 * t2
    inv = 1.0 / det
    return (
        (c00 * h0 + c01 * h1 + c02 * h2) * inv,
        (c01 * h0 + c11 * h1 + c12 * h2) * inv,
        (c02 * h0 + c12 * h1 + c22 * h2) * inv,
    )


def interaction_force(
    geometry: ArmGeometry,
    q: Sequence[float],
    tau_ext: Sequence[float],
    damping_m: float = 0.02,
    manipulability_threshold: float = 0.01,
) -> tuple[float, ...]:
    """f_ext = J(q)^-T tau_ext (damped least squares near singularities), task-space tuple."""
    return dls_transpose(kinematics.jacobian(geometry, q), tau_ext, damping_m, manipulability_threshold)


@dataclass(frozen=True)
class InteractionEstimate:
    tau_f_hat: tuple[float, ...]
    tau_db: tuple[float, ...]
    tau_ext: tuple[float, ...]
    f_ext: tuple[float, ...]
    clamped: tuple[bool, ...]


class InteractionEstimator:
    """TorqueEstimator + database + model terms + J^-T: the estimator chain of METHOD.md 4.1-4.4.

    Without a database the static torque is the rigid-body gravity model g(q) (no friction, no
    estimator-bias cancellation; a calibrated database is the intended use).
    ``model_inertia`` False drops the M q_dd + C q_d correction (the paper's form).
    """

    def __init__(
        self,
        geometry: ArmGeometry,
        drives: Sequence[DriveParams],
        database: TorqueDatabase | None = None,
        iterations: int = 1,
        model_inertia: bool = True,
        dls_damping_m: float = 0.02,
        dls_manipulability_threshold: float = 0.01,
    ):
        if len(drives) != geometry.n:
            raise ValueError("one DriveParams per joint is needed")
        if database is not None and database.n != geometry.n:
            raise ValueError("database and geometry disagree on the number of joints")
        self.geometry = geometry
        self.torque = TorqueEstimator(drives, iterations)
        self.database = database
        self.model_inertia = model_inertia
        self._invdyn = InverseDynamics(geometry)
        self.dls_damping_m = dls_damping_m
        self.dls_manipulability_threshold = dls_manipulability_threshold

    def reset(self, torsion_rad: Sequence[float]) -> None:
        self.torque.reset(torsion_rad)

    def static_torque(self, q: Sequence[float], qd: Sequence[float]) -> tuple[float, ...]:
        if self.database is not None:
            return self.database.lookup(q, qd)
        return kinematics.gravity_torque(self.geometry, q)

    def update(
        self,
        q: Sequence[float],
        qd: Sequence[float],
        torsion_rad: Sequence[float],
        qdd_ref: Sequence[float] | None,
        jac=None,
    ) -> InteractionEstimate:
        g = self.geometry
        tau = self.torque.update(torsion_rad)
        tdb = self.static_torque(q, qd)
        if self.model_inertia and qdd_ref is not None:
            model = self._invdyn(q, qd, qdd_ref)
            text = tuple([tdb[i] - tau[i] + model[i] for i in range(len(q))])
        else:
            text = tuple([tdb[i] - tau[i] for i in range(len(q))])
        j = kinematics.jacobian(g, q) if jac is None else jac
        f = dls_transpose(j, text, self.dls_damping_m, self.dls_manipulability_threshold)
        return InteractionEstimate(tau, tdb, text, f, self.torque.clamped)


# =============================================================================== stiffness


