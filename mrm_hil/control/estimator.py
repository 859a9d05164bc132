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
2. :class:`TorqueDatabase` - tau_db(q, sgn q_d): the static drive torque recorded by a calibration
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
:class:`StiffnessIdentifier` fits the drive's low-torque stiffness per joint (and c_f when the
torque range resolves it) and the motor-to-link offset error from static holds.
"""

from __future__ import annotations

import hashlib
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.errors import ConfigError

__all__ = [
    "InverseDynamics",
    "TorqueEstimator",
    "TorqueDatabase",
    "DatabaseRecorder",
    "InteractionEstimate",
    "InteractionEstimator",
    "interaction_torque",
    "interaction_force",
    "StiffnessIdentifier",
    "JointStiffnessFit",
    "StiffnessFit",
]

DB_FORMAT = "mrm-hil/torque-db"
DB_VERSION = 1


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


def _sat(x: float) -> float:
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


class TorqueDatabase:
    """Static drive-torque table tau_db(q, sgn q_d) (METHOD.md 4.2 and 9.4).

    Grid: ``n_points[d]`` nodes from ``q_min[d]`` to ``q_max[d]`` per joint d; q outside the grid is
    clamped to its edge. ``table_pos[i]`` / ``table_neg[i]`` hold joint i's torque (N*m, link side)
    at every node for q_d_i > 0 / q_d_i < 0, as flat row-major arrays (last joint fastest).
    ``lookup`` blends the two with w = (1 + sat(q_d_i / blend_velocity_rad_s))/2.
    ``coverage`` holds, per direction, the fraction of nodes that got data from the calibration
    (the rest were filled from their neighbours / the gravity model).
    """

    def __init__(
        self,
        q_min: Sequence[float],
        q_max: Sequence[float],
        n_points: Sequence[int],
        table_pos: np.ndarray,
        table_neg: np.ndarray,
        profile_hash: str = "",
        blend_velocity_rad_s: float = 0.02,
        coverage: tuple[float, float] = (1.0, 1.0),
        drives: Sequence[DriveParams] | None = None,
        torsion_offset_rad: Sequence[float] | None = None,
        info_json: str = "",
    ):
        self.n = len(q_min)
        if not (len(q_max) == self.n == len(n_points)) or not 1 <= self.n <= 3:
            raise ValueError("q_min, q_max, n_points need one entry per joint (1..3 joints)")
        self.q_min = tuple(float(v) for v in q_min)
        self.q_max = tuple(float(v) for v in q_max)
        self.n_points = tuple(int(v) for v in n_points)
        if any(m < 2 for m in self.n_points):
            raise ValueError("n_points must be >= 2 per joint")
        if any(not hi > lo for lo, hi in zip(self.q_min, self.q_max)):
            raise ValueError("q_max must exceed q_min for every joint")
        shape = (self.n, *self.n_points)
        tp = np.asarray(table_pos, dtype=float).reshape(shape)
        tn = np.asarray(table_neg, dtype=float).reshape(shape)
        if not (np.all(np.isfinite(tp)) and np.all(np.isfinite(tn))):
            raise ValueError("database tables must be finite")
        self.table_pos_array = tp
        self.table_neg_array = tn
        self.profile_hash = str(profile_hash)
        self.blend_velocity_rad_s = float(blend_velocity_rad_s)
        if not self.blend_velocity_rad_s > 0.0:
            raise ValueError("blend_velocity_rad_s must be positive")
        self.coverage = (float(coverage[0]), float(coverage[1]))
        # calibration results that travel with the table (mrm_hil/calibration.py): the drive law
        # the table was recorded with (identified stiffness) and the torsion offsets; None for a
        # plain table (the estimator then uses the nominal drives and no offsets)
        self.drives = None if drives is None else tuple(drives)
        if self.drives is not None and len(self.drives) != self.n:
            raise ValueError("drives needs one DriveParams per joint")
        self.torsion_offset_rad = None if torsion_offset_rad is None else tuple(float(v) for v in torsion_offset_rad)
        if self.torsion_offset_rad is not None and (
            len(self.torsion_offset_rad) != self.n or not all(math.isfinite(v) for v in self.torsion_offset_rad)
        ):
            raise ValueError("torsion_offset_rad needs one finite value per joint")
        self.info_json = str(info_json)
        # hot-path copies as plain lists
        self._pos = [tp[i].ravel().tolist() for i in range(self.n)]
        self._neg = [tn[i].ravel().tolist() for i in range(self.n)]
        self._step = tuple((hi - lo) / (m - 1) for lo, hi, m in zip(self.q_min, self.q_max, self.n_points))
        self._inv_step = tuple(1.0 / s for s in self._step)
        strides = []
        acc = 1
        for m in reversed(self.n_points):
            strides.append(acc)
            acc *= m
        self._strides = tuple(reversed(strides))
        self._inv_blend = 1.0 / self.blend_velocity_rad_s
        self._tops = tuple(m - 1 for m in self.n_points)

    # ------------------------------------------------------------------ lookup
    def grid_axes(self) -> list[np.ndarray]:
        return [np.linspace(lo, hi, m) for lo, hi, m in zip(self.q_min, self.q_max, self.n_points)]

    def lookup(self, q: Sequence[float], qd: Sequence[float]) -> tuple[float, ...]:
        """tau_db(q, q_d), N*m link side, one per joint."""
        n = self.n
        if n == 2:
            # the per-cycle case written out (no per-joint loop or corner list): the same
            # arithmetic as the general path below
            lo0, lo1 = self.q_min
            inv0, inv1 = self._inv_step
            top0, top1 = self._tops
            u = (q[0] - lo0) * inv0
            if u <= 0.0:
                i0, w0 = 0, 0.0
            elif u >= top0:
                i0, w0 = top0 - 1, 1.0
            else:
                i0 = int(u)
                if i0 >= top0:
                    i0 = top0 - 1
                w0 = u - i0
            u = (q[1] - lo1) * inv1
            if u <= 0.0:
                i1, w1 = 0, 0.0
            elif u >= top1:
                i1, w1 = top1 - 1, 1.0
            else:
                i1 = int(u)
                if i1 >= top1:
                    i1 = top1 - 1
                w1 = u - i1
            s1 = self._strides[0]
            b0 = i0 * s1 + i1
            b1 = b0 + s1
            c00 = (1.0 - w0) * (1.0 - w1)
            c01 = (1.0 - w0) * w1
            c10 = w0 * (1.0 - w1)
            c11 = w0 * w1
            inv_blend = self._inv_blend
            tp, tn = self._pos[0], self._neg[0]
            vp = c00 * tp[b0] + c01 * tp[b0 + 1] + c10 * tp[b1] + c11 * tp[b1 + 1]
            vn = c00 * tn[b0] + c01 * tn[b0 + 1] + c10 * tn[b1] + c11 * tn[b1 + 1]
            x = qd[0] * inv_blend
            x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
            t0 = vn + (0.5 + 0.5 * x) * (vp - vn)
            tp, tn = self._pos[1], self._neg[1]
            vp = c00 * tp[b0] + c01 * tp[b0 + 1] + c10 * tp[b1] + c11 * tp[b1 + 1]
            vn = c00 * tn[b0] + c01 * tn[b0 + 1] + c10 * tn[b1] + c11 * tn[b1 + 1]
            x = qd[1] * inv_blend
            x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
            return (t0, vn + (0.5 + 0.5 * x) * (vp - vn))
        if n == 3:
            return self._lookup_3(q, qd)
        return self._lookup_general(q, qd)

    def _grid_cell(self, q: Sequence[float]) -> tuple[int, list[float]]:
        """The flat index of q's cell's lower corner and q's fraction across it, per joint (q
        outside the grid: clamped to the edge cell)."""
        base = 0
        fr = []
        for d in range(self.n):
            u = (q[d] - self.q_min[d]) * self._inv_step[d]
            top = self._tops[d]
            if u <= 0.0:
                i, w = 0, 0.0
            elif u >= top:
                i, w = top - 1, 1.0
            else:
                i = int(u)
                if i >= top:
                    i = top - 1
                w = u - i
            base += i * self._strides[d]
            fr.append(w)
        return base, fr

    def _lookup_general(self, q: Sequence[float], qd: Sequence[float]) -> tuple[float, ...]:
        n = self.n
        strides = self._strides
        base, fr = self._grid_cell(q)
        # generic 1..3 joints: 2^n corners
        corners = []
        for mask in range(1 << n):
            off = base
            wt = 1.0
            for d in range(n):
                if mask >> (n - 1 - d) & 1:
                    off += strides[d]
                    wt *= fr[d]
                else:
                    wt *= 1.0 - fr[d]
            corners.append((off, wt))
        out = []
        for j in range(n):
            tp = self._pos[j]
            tn = self._neg[j]
            vp = 0.0
            vn = 0.0
            for off, wt in corners:
                vp += wt * tp[off]
                vn += wt * tn[off]
            a = 0.5 + 0.5 * _sat(qd[j] * self._inv_blend)
            out.append(vn + a * (vp - vn))
        return tuple(out)

    def _lookup_3(self, q: Sequence[float], qd: Sequence[float]) -> tuple[float, ...]:
        # the general path's arithmetic for 3 joints, written out in its order (corners by mask
        # 0..7, weights multiplied joint 0 first): the same bits, ~3x faster
        base, fr = self._grid_cell(q)
        s0, s1, s2 = self._strides
        f0, f1, f2 = fr
        g0, g1, g2 = 1.0 - f0, 1.0 - f1, 1.0 - f2
        o0 = base
        o1 = o0 + s2
        o2 = o0 + s1
        o3 = o2 + s2
        o4 = o0 + s0
        o5 = o4 + s2
        o6 = o4 + s1
        o7 = o6 + s2
        w0 = g0 * g1 * g2
        w1 = g0 * g1 * f2
        w2 = g0 * f1 * g2
        w3 = g0 * f1 * f2
        w4 = f0 * g1 * g2
        w5 = f0 * g1 * f2
        w6 = f0 * f1 * g2
        w7 = f0 * f1 * f2
        inv_blend = self._inv_blend
        out = []
        for j in range(3):
            tp = self._pos[j]
            tn = self._neg[j]
            vp = (0.0 + w0 * tp[o0] + w1 * tp[o1] + w2 * tp[o2] + w3 * tp[o3]
                  + w4 * tp[o4] + w5 * tp[o5] + w6 * tp[o6] + w7 * tp[o7])
            vn = (0.0 + w0 * tn[o0] + w1 * tn[o1] + w2 * tn[o2] + w3 * tn[o3]
                  + w4 * tn[o4] + w5 * tn[o5] + w6 * tn[o6] + w7 * tn[o7])
            x = qd[j] * inv_blend
            x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
            out.append(vn + (0.5 + 0.5 * x) * (vp - vn))
        return tuple(out)

    # --------------------------------------------------------------- building
    @classmethod
    def from_function(
        cls,
        q_min: Sequence[float],
        q_max: Sequence[float],
        n_points: Sequence[int],
        fn_pos,
        fn_neg=None,
        profile_hash: str = "",
        blend_velocity_rad_s: float = 0.02,
    ) -> "TorqueDatabase":
        """Table from functions q -> torques (e.g. the gravity model: an uncalibrated database)."""
        fn_neg = fn_pos if fn_neg is None else fn_neg
        n = len(q_min)
        axes = [np.linspace(lo, hi, m) for lo, hi, m in zip(q_min, q_max, n_points)]
        mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
        tp = np.array([fn_pos(tuple(row)) for row in mesh]).T.reshape(n, *n_points)
        tn = np.array([fn_neg(tuple(row)) for row in mesh]).T.reshape(n, *n_points)
        return cls(q_min, q_max, n_points, tp, tn, profile_hash, blend_velocity_rad_s)

    @classmethod
    def from_samples(
        cls,
        q: np.ndarray,
        qd: np.ndarray,
        tau_f_hat: np.ndarray,
        q_min: Sequence[float],
        q_max: Sequence[float],
        n_points: Sequence[int],
        geometry: ArmGeometry | None = None,
        qdd: np.ndarray | None = None,
        profile_hash: str = "",
        static_velocity_rad_s: float = 0.005,
        blend_velocity_rad_s: float = 0.02,
        fill_iterations: int = 500,
        refine_iterations: int = 30,
        min_node_weight: float = 3.0,
    ) -> "TorqueDatabase":
        """Build the table from a calibration run's samples (arrays of shape (N, n)).

        With ``geometry``, the model inertial torque M(q) qdd + C(q, qd) qd is removed from each
        sample first (qdd: the reference acceleration of the sweep; zeros if None), and nodes that
        got no data are filled with the gravity model plus the neighbours' mean residual;
        without it they are filled from their neighbours only. A sample whose joint-i speed is
        below ``static_velocity_rad_s`` counts for both directions of joint i. The residual
        against the gravity model (zero model without geometry) is fitted on the nodes by
        ``refine_iterations`` of SIRT, i.e. least squares through the multilinear interpolation
        of ``lookup`` (the first iteration is the weighted mean of the samples around a node);
        a node whose summed sample weight is below ``min_node_weight`` (~samples) counts as
        having no data and is filled from its neighbours.
        """
        q = np.atleast_2d(np.asarray(q, dtype=float))
        qd = np.atleast_2d(np.asarray(qd, dtype=float))
        tau = np.atleast_2d(np.asarray(tau_f_hat, dtype=float)).copy()
        n = len(q_min)
        if q.shape != qd.shape or q.shape != tau.shape or q.shape[1] != n:
            raise ValueError("q, qd and tau_f_hat must all have shape (N, n_joints)")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd)) and np.all(np.isfinite(tau))):
            raise ValueError("calibration samples must be finite")
        if geometry is not None:
            if geometry.n != n:
                raise ValueError("geometry and samples disagree on the number of joints")
            acc = np.zeros_like(q) if qdd is None else np.asarray(qdd, dtype=float).reshape(q.shape)
            for k in range(q.shape[0]):
                qk = tuple(q[k])
                m = kinematics.mass_matrix(geometry, qk)
                c = kinematics.coriolis_times_qd(geometry, qk, tuple(qd[k]))
                for i in range(n):
                    tau[k, i] -= sum(m[i][j] * acc[k, j] for j in range(n)) + c[i]
        shape = tuple(int(v) for v in n_points)
        qmin = np.asarray(q_min, dtype=float)
        qmax = np.asarray(q_max, dtype=float)
        step = (qmax - qmin) / (np.asarray(shape) - 1)
        u = np.clip((q - qmin) / step, 0.0, np.asarray(shape) - 1.0)
        idx = np.minimum(np.floor(u).astype(int), np.asarray(shape) - 2)
        fr = u - idx
        n_nodes = int(np.prod(shape))
        strides = np.array([int(np.prod(shape[d + 1 :])) for d in range(n)])
        if geometry is not None:
            axes = [np.linspace(lo, hi, m) for lo, hi, m in zip(q_min, q_max, shape)]
            mesh = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
            prior = np.array([kinematics.gravity_torque(geometry, tuple(row)) for row in mesh])  # (nodes, n)
        else:
            prior = np.zeros((n_nodes, n))
        if geometry is not None:
            g_samples = np.array([kinematics.gravity_torque(geometry, tuple(row)) for row in q])
        else:
            g_samples = np.zeros_like(q)
        # corner offsets and multilinear weights of every sample (the rows of the lookup operator)
        offs = []
        wts = []
        for mask in range(1 << n):
            off = (idx * strides).sum(axis=1)
            wt = np.ones(q.shape[0])
            for d in range(n):
                if mask >> (n - 1 - d) & 1:
                    off = off + strides[d]
                    wt = wt * fr[:, d]
                else:
                    wt = wt * (1.0 - fr[:, d])
            offs.append(off)
            wts.append(wt)
        tables = []
        coverage = []
        for sign in (1.0, -1.0):
            tab = np.zeros((n, n_nodes))
            got_any = np.zeros(n_nodes, dtype=bool)
            for i in range(n):
                sel = (sign * qd[:, i] > 0.0) | (np.abs(qd[:, i]) < static_velocity_rad_s)
                if not np.any(sel):
                    tab[i] = prior[:, i]
                    continue
                o = [x[sel] for x in offs]
                w = [x[sel] for x in wts]
                den = np.zeros(n_nodes)
                for oc, wc in zip(o, w):
                    np.add.at(den, oc, wc)
                have = den >= min_node_weight
                got_any |= have
                # residual against the gravity model, fitted by SIRT (a least-squares fit of the
                # node values through the interpolation): exact for a residual that is
                # multilinear in q, unlike a plain weighted mean of nearby samples
                r_s = tau[sel, i] - g_samples[sel, i]
                resid = np.zeros(n_nodes)
                for _ in range(refine_iterations):
                    pred = np.zeros(len(r_s))
                    for oc, wc in zip(o, w):
                        pred += wc * resid[oc]
                    err = r_s - pred
                    num = np.zeros(n_nodes)
                    for oc, wc in zip(o, w):
                        np.add.at(num, oc, wc * err)
                    resid[have] += num[have] / (den[have] + 0.5 * min_node_weight)
                filled = _fill(resid.reshape(shape), have.reshape(shape), fill_iterations).ravel()
                tab[i] = prior[:, i] + filled
            tables.append(tab.reshape(n, *shape))
            coverage.append(float(got_any.mean()))
        return cls(q_min, q_max, shape, tables[0], tables[1], profile_hash, blend_velocity_rad_s, tuple(coverage))

    # ---------------------------------------------------------- serialization
    def content_hash(self) -> str:
        h = hashlib.sha256()
        for arr in (np.asarray(self.q_min), np.asarray(self.q_max), np.asarray(self.n_points, dtype=float),
                    self.table_pos_array, self.table_neg_array):
            h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
        h.update(self.profile_hash.encode())
        if self.drives is not None:
            h.update(np.ascontiguousarray(self._drive_array(), dtype="<f8").tobytes())
        if self.torsion_offset_rad is not None:
            h.update(np.ascontiguousarray(self.torsion_offset_rad, dtype="<f8").tobytes())
        if self.info_json:
            h.update(self.info_json.encode())
        return h.hexdigest()[:16]

    def _drive_array(self) -> np.ndarray:
        return np.array(
            [[d.gear_ratio, d.k_f0_nm_per_rad, d.c_f_per_nm, d.k_w0_nm_per_rad, d.c_w_per_nm] for d in self.drives],
            dtype=float,
        )

    def to_bytes(self) -> bytes:
        """npz (no pickles): format, version, grid, both tables, blend velocity, coverage, hashes."""
        buf = io.BytesIO()
        extra = {}
        if self.drives is not None:
            extra["drives"] = self._drive_array()  # columns: gamma, k_f0, c_f, k_w0, c_w
        if self.torsion_offset_rad is not None:
            extra["torsion_offset_rad"] = np.asarray(self.torsion_offset_rad, dtype=float)
        if self.info_json:
            extra["info_json"] = np.array(self.info_json)
        np.savez_compressed(
            buf,
            format=np.array(DB_FORMAT),
            version=np.array(DB_VERSION),
            q_min=np.asarray(self.q_min, dtype=float),
            q_max=np.asarray(self.q_max, dtype=float),
            n_points=np.asarray(self.n_points, dtype=np.int64),
            table_pos=self.table_pos_array,
            table_neg=self.table_neg_array,
            blend_velocity_rad_s=np.array(self.blend_velocity_rad_s),
            coverage=np.asarray(self.coverage, dtype=float),
            profile_hash=np.array(self.profile_hash),
            content_hash=np.array(self.content_hash()),
            **extra,
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, expected_profile_hash: str | None = None) -> "TorqueDatabase":
        """Inverse of to_bytes. Raises ConfigError on a foreign/corrupt file or a hash mismatch."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                fmt = str(z["format"])
                version = int(z["version"])
                if fmt != DB_FORMAT:
                    raise ConfigError(f"not an mrm-hil torque database (format {fmt!r})")
                if version != DB_VERSION:
                    raise ConfigError(f"torque database version {version} is not supported (expected {DB_VERSION})")
                db = cls(
                    z["q_min"].tolist(),
                    z["q_max"].tolist(),
                    z["n_points"].tolist(),
                    z["table_pos"],
                    z["table_neg"],
                    str(z["profile_hash"]),
                    float(z["blend_velocity_rad_s"]),
                    tuple(z["coverage"].tolist()),
                    drives=(
                        tuple(DriveParams(*(float(v) for v in row)) for row in z["drives"]) if "drives" in z.files else None
                    ),
                    torsion_offset_rad=z["torsion_offset_rad"].tolist() if "torsion_offset_rad" in z.files else None,
                    info_json=str(z["info_json"]) if "info_json" in z.files else "",
                )
                stored = str(z["content_hash"])
        except ConfigError:
            raise
        except Exception as e:  # zipfile/numpy/key errors: a corrupt file
            raise ConfigError(f"torque database cannot be read: {e}") from e
        if stored != db.content_hash():
            raise ConfigError("torque database content hash does not match its data (corrupt file)")
        if expected_profile_hash is not None and db.profile_hash != expected_profile_hash:
            raise ConfigError(
                f"torque database was recorded for profile hash {db.profile_hash!r}, "
                f"this profile's is {expected_profile_hash!r}: run calibrate again"
            )
        return db

    def with_profile_hash(self, profile_hash: str) -> "TorqueDatabase":
        return TorqueDatabase(self.q_min, self.q_max, self.n_points, self.table_pos_array, self.table_neg_array,
                              profile_hash, self.blend_velocity_rad_s, self.coverage, self.drives,
                              self.torsion_offset_rad, self.info_json)

    def with_calibration(
        self, drives: Sequence[DriveParams] | None, torsion_offset_rad: Sequence[float] | None, info_json: str = ""
    ) -> "TorqueDatabase":
        """A copy carrying the calibrated drive law, the torsion offsets and a JSON report."""
        return TorqueDatabase(self.q_min, self.q_max, self.n_points, self.table_pos_array, self.table_neg_array,
                              self.profile_hash, self.blend_velocity_rad_s, self.coverage, drives,
                              torsion_offset_rad, info_json)

    @property
    def info(self) -> dict:
        """The calibration report stored with the table ({} if none)."""
        import json

        return json.loads(self.info_json) if self.info_json else {}


def _fill(values: np.ndarray, have: np.ndarray, iterations: int) -> np.ndarray:
    """Fill the nodes without data by repeated neighbour averaging (a discrete Laplace fill)."""
    out = np.where(have, values, values[have].mean())
    if have.all():
        return out
    free = ~have
    for _ in range(iterations):
        acc = np.zeros_like(out)
        cnt = np.zeros_like(out)
        for ax in range(out.ndim):
            for shift in (1, -1):
                rolled = np.roll(out, shift, axis=ax)
                valid = np.ones_like(out, dtype=bool)
                sl = [slice(None)] * out.ndim
                sl[ax] = 0 if shift == 1 else -1
                valid[tuple(sl)] = False
                acc += np.where(valid, rolled, 0.0)
                cnt += valid
        out = np.where(free, acc / np.maximum(cnt, 1), out)
    return out


class DatabaseRecorder:
    """Collects calibration samples cycle by cycle (plain list appends); ``build`` makes the table."""

    def __init__(self, n: int):
        self.n = int(n)
        self.q: list[tuple[float, ...]] = []
        self.qd: list[tuple[float, ...]] = []
        self.qdd: list[tuple[float, ...]] = []
        self.tau: list[tuple[float, ...]] = []

    def add(self, q: Sequence[float], qd: Sequence[float], tau_f_hat: Sequence[float], qdd_ref: Sequence[float] | None = None) -> None:
        self.q.append(tuple(q))
        self.qd.append(tuple(qd))
        self.tau.append(tuple(tau_f_hat))
        self.qdd.append(tuple(qdd_ref) if qdd_ref is not None else (0.0,) * self.n)

    def __len__(self) -> int:
        return len(self.q)

    def build(self, q_min, q_max, n_points, geometry: ArmGeometry | None = None, profile_hash: str = "", **kw) -> TorqueDatabase:
        if not self.q:
            raise ValueError("no calibration samples recorded")
        return TorqueDatabase.from_samples(
            np.array(self.q), np.array(self.qd), np.array(self.tau), q_min, q_max, n_points,
            geometry=geometry, qdd=np.array(self.qdd), profile_hash=profile_hash, **kw,
        )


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


@dataclass(frozen=True)
class JointStiffnessFit:
    joint: int
    n_holds: int
    low_torque_stiffness_nm_per_rad: float
    low_torque_stiffness_std: float
    k_f0_nm_per_rad: float
    k_w0_nm_per_rad: float
    c_f_per_nm: float
    c_f_resolved: bool
    c_f_std: float
    offset_rad: float  # torsion offset (motor-to-link offset error, link side): measured - model
    offset_std_rad: float
    residual_rms_rad: float
    torque_range_nm: tuple[float, float]
    message: str
    stiffness_identified: bool = True  # False: the holds' torsion span was too small; nominal kept
    stiffness_message: str = ""

    def fitted_drive(self, nominal: DriveParams) -> DriveParams:
        return replace(
            nominal, k_f0_nm_per_rad=self.k_f0_nm_per_rad, k_w0_nm_per_rad=self.k_w0_nm_per_rad, c_f_per_nm=self.c_f_per_nm
        )


@dataclass(frozen=True)
class StiffnessFit:
    joints: tuple[JointStiffnessFit, ...]

    def drives(self, nominal: Sequence[DriveParams]) -> tuple[DriveParams, ...]:
        return tuple(f.fitted_drive(p) for f, p in zip(self.joints, nominal))

    @property
    def offsets_rad(self) -> tuple[float, ...]:
        return tuple(f.offset_rad for f in self.joints)


class StiffnessIdentifier:
    """Drive stiffness and torsion offset from static holds at several poses.

    For each hold: the arm at rest at pose q in position control (no human), the torsion averaged
    over the hold, and the torque reference tau_g(q) from the rigid-body gravity model
    (:func:`mrm_hil.model.kinematics.gravity_torque`; a static hold carries exactly the gravity
    torque plus the link friction it stopped against, which averaging holds approached from both
    sides removes). Per joint the model

        torsion = s * torsion_nominal_shape(tau; c_f) + offset

    is fitted by least squares, s scaling the whole compliance (k_f0 and k_w0 together, i.e. the
    low-torque stiffness is low_torque_stiffness(nominal)/s). c_f (the arctan shape) is fitted as
    well only when the torque range resolves it: its standard error must be below
    ``cf_resolution_rel`` of its value; otherwise it stays nominal and the message says why.
    The offset is the fit's intercept: the error of the motor-to-link offset (homing) in link rad.
    A gravity-model error scales the reference torques and shows up as a stiffness error.
    """

    def __init__(
        self,
        geometry: ArmGeometry,
        drives: Sequence[DriveParams],
        torsion_noise_rad: float = 2 * math.pi / 2**19 / math.sqrt(12.0),
        cf_resolution_rel: float = 0.10,
        min_span_noise: float = 25.0,
    ):
        if len(drives) != geometry.n:
            raise ValueError("one DriveParams per joint is needed")
        self.geometry = geometry
        self.drives = tuple(drives)
        self.torsion_noise_rad = float(torsion_noise_rad)
        self.cf_resolution_rel = float(cf_resolution_rel)
        self.min_span_noise = float(min_span_noise)
        self._holds: list[tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]] = []

    def add_hold(self, q_rad: Sequence[float], torsion_rad: Sequence[float], tau_reference_nm: Sequence[float] | None = None) -> None:
        q = tuple(float(v) for v in q_rad)
        tau = kinematics.gravity_torque(self.geometry, q) if tau_reference_nm is None else tuple(float(v) for v in tau_reference_nm)
        self._holds.append((q, tuple(float(v) for v in torsion_rad), tau))

    def __len__(self) -> int:
        return len(self._holds)

    def fit(self) -> StiffnessFit:
        if len(self._holds) < 2:
            raise ValueError("at least two holds at different torques are needed")
        return StiffnessFit(tuple(self._fit_joint(i) for i in range(self.geometry.n)))

    def _fit_joint(self, i: int) -> JointStiffnessFit:
        p0 = self.drives[i]
        tau = np.array([h[2][i] for h in self._holds])
        y = np.array([h[1][i] for h in self._holds])
        nh = len(tau)
        k_low0 = compliance.low_torque_stiffness(p0)
        rng = (float(tau.min()), float(tau.max()))
        if rng[1] - rng[0] < 1e-6:
            raise ValueError(f"joint {i}: all holds carry the same torque; the stiffness is not observable")

        def shape(cf: float) -> np.ndarray:
            p = replace(p0, c_f_per_nm=cf)
            return np.array([compliance.torsion_from_torque(p, t) for t in tau])

        # linear fit with the nominal shape: y = s * shape + offset
        a = np.column_stack([shape(p0.c_f_per_nm), np.ones(nh)])
        sol, *_ = np.linalg.lstsq(a, y, rcond=None)
        s_lin, off_lin = float(sol[0]), float(sol[1])
        res = y - a @ sol
        # observability of the stiffness: the nominal torsion span of the holds against the
        # torsion noise (the link encoder's quantization); too small a span leaves s to noise
        span = float(np.ptp(shape(p0.c_f_per_nm)))
        if span < self.min_span_noise * self.torsion_noise_rad:
            off0 = float(np.mean(y - shape(p0.c_f_per_nm)))
            res0 = y - shape(p0.c_f_per_nm) - off0
            why = (
                f"stiffness not identified: the holds span {rng[0]:.2f}..{rng[1]:.2f} N*m, a torsion of "
                f"{span:.2e} rad < {self.min_span_noise:g} x the torsion noise {self.torsion_noise_rad:.1e} rad; kept nominal"
            )
            return JointStiffnessFit(
                joint=i, n_holds=nh, low_torque_stiffness_nm_per_rad=k_low0, low_torque_stiffness_std=math.inf,
                k_f0_nm_per_rad=p0.k_f0_nm_per_rad, k_w0_nm_per_rad=p0.k_w0_nm_per_rad, c_f_per_nm=p0.c_f_per_nm,
                c_f_resolved=False, c_f_std=math.inf, offset_rad=off0,
                offset_std_rad=self.torsion_noise_rad / math.sqrt(nh),
                residual_rms_rad=float(math.sqrt(float(res0 @ res0) / nh)), torque_range_nm=rng,
                message=f"c_f not fitted (stiffness not observable); kept nominal {p0.c_f_per_nm:.4g}",
                stiffness_identified=False, stiffness_message=why,
            )
        dof = max(nh - 2, 1)
        sigma = max(math.sqrt(float(res @ res) / dof), self.torsion_noise_rad)
        cov = sigma**2 * np.linalg.pinv(a.T @ a)
        s, off, cf = s_lin, off_lin, p0.c_f_per_nm
        cov_s, cov_off = float(cov[0, 0]), float(cov[1, 1])
        cf_std = math.inf
        resolved = False
        msg = ""
        if nh >= 4:
            # Gauss-Newton on (s, offset, u = ln c_f) from the linear solution (c_f stays positive)
            x = np.array([s, off, math.log(cf)])
            ok = True
            for _ in range(40):
                c_now = math.exp(x[2])
                f0 = x[0] * shape(c_now) + x[1]
                h = 1e-4
                dcf = x[0] * (shape(c_now * math.exp(h)) - shape(c_now * math.exp(-h))) / (2 * h)
                jm = np.column_stack([shape(c_now), np.ones(nh), dcf])
                step, *_ = np.linalg.lstsq(jm, y - f0, rcond=None)
                step[2] = max(-1.0, min(1.0, step[2]))  # at most a factor e per step in c_f
                x = x + step
                if not (-12.0 < x[2] < 2.0):  # c_f outside 6e-6..7 1/(N*m): not identifiable
                    ok = False
                    break
                if np.all(np.abs(step) <= 1e-12 * (1 + np.abs(x))):
                    break
            if ok:
                c_fit = math.exp(x[2])
                f0 = x[0] * shape(c_fit) + x[1]
                res_nl = y - f0
                sigma_nl = max(math.sqrt(float(res_nl @ res_nl) / max(nh - 3, 1)), self.torsion_noise_rad)
                h = 1e-4
                dcf = x[0] * (shape(c_fit * math.exp(h)) - shape(c_fit * math.exp(-h))) / (2 * h)
                jm = np.column_stack([shape(c_fit), np.ones(nh), dcf])
                cov_nl = sigma_nl**2 * np.linalg.pinv(jm.T @ jm)
                cf_std = c_fit * math.sqrt(max(float(cov_nl[2, 2]), 0.0))  # std of c_f from std of ln c_f
            else:
                c_fit = math.nan
            # resolved: a small relative standard error, a value within a factor 3 of nominal, and
            # a torque range whose arctan bend (1 - atan(x)/x at the largest |c_f tau|) moves the
            # torsion by more than 3 noise steps
            x_max = p0.c_f_per_nm * max(abs(rng[0]), abs(rng[1]))
            bend = (1.0 - math.atan(x_max) / x_max) * float(np.max(np.abs(shape(p0.c_f_per_nm)))) if x_max > 0 else 0.0
            plausible = ok and math.isfinite(c_fit) and p0.c_f_per_nm / 3.0 <= c_fit <= 3.0 * p0.c_f_per_nm
            if plausible and cf_std < self.cf_resolution_rel * c_fit and bend > 3.0 * self.torsion_noise_rad:
                resolved = True
                s, off, cf = float(x[0]), float(x[1]), c_fit
                cov_s, cov_off = float(cov_nl[0, 0]), float(cov_nl[1, 1])
                res = res_nl
                msg = f"c_f resolved: {cf:.4g} +- {cf_std:.2g} 1/(N*m)"
            else:
                msg = (
                    f"c_f not resolved by torques {rng[0]:.2f}..{rng[1]:.2f} N*m (fit {c_fit:.3g} +- {cf_std:.2g}; "
                    f"arctan bend {bend:.1e} rad vs torsion noise {self.torsion_noise_rad:.1e}); kept nominal {p0.c_f_per_nm:.4g}"
                )
        else:
            msg = f"c_f not fitted: {nh} holds (4 or more needed); kept nominal {p0.c_f_per_nm:.4g}"
        # low-torque stiffness of the fitted law
        p_fit = replace(p0, k_f0_nm_per_rad=p0.k_f0_nm_per_rad / s, k_w0_nm_per_rad=p0.k_w0_nm_per_rad / s, c_f_per_nm=cf)
        k_low = compliance.low_torque_stiffness(p_fit)
        k_std = k_low0 * math.sqrt(max(cov_s, 0.0)) / (s * s)
        return JointStiffnessFit(
            joint=i,
            n_holds=nh,
            low_torque_stiffness_nm_per_rad=k_low,
            low_torque_stiffness_std=k_std,
            k_f0_nm_per_rad=p_fit.k_f0_nm_per_rad,
            k_w0_nm_per_rad=p_fit.k_w0_nm_per_rad,
            c_f_per_nm=cf,
            c_f_resolved=resolved,
            c_f_std=cf_std,
            offset_rad=off,
            offset_std_rad=math.sqrt(max(cov_off, 0.0)),
            residual_rms_rad=float(math.sqrt(float(res @ res) / nh)),
            torque_range_nm=rng,
            message=msg,
            stiffness_identified=True,
            stiffness_message=(
                f"stiffness identified from {nh} holds over {rng[0]:.2f}..{rng[1]:.2f} N*m "
                f"(std {k_std:.0f} N*m/rad)"
            ),
        )
