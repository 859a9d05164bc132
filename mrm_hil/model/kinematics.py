"""Planar serial arm with 1..3 parallel joint axes: kinematics and rigid-body dynamics.

Conventions (docs/ARCHITECTURE.md): joint 0 sits at the origin, q[0] is measured from +x,
counter-clockwise positive; link i's absolute angle is q[0] + ... + q[i]. Each link is a uniform
rod (centre of mass at l/2, inertia m*l^2/12 about it) plus an optional point mass at its distal
end. Task space is (x, y) of the tip for 1..2 joints and (x, y, phi) for 3 joints, phi being the
absolute angle of the last link.

Everything here is plain Python floats and tuples: the controller calls these functions every
1 ms cycle with n <= 3, where numpy's per-call overhead (0.3-3 us per tiny array op) would cost
more than the arithmetic itself.

The link-side dynamics these functions describe are

    M(q) q_dd + C(q, q_d) q_d + g(q) = tau

with M the mass matrix, C q_d the velocity-product (Coriolis and centripetal) torques and g the
gravity torque (the gradient of the potential energy). Motor-rotor inertia is not part of M: the
plant adds it through its own coordinates (mrm_hil/emulator/plant.py).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

__all__ = [
    "ArmGeometry",
    "forward_kinematics",
    "jacobian",
    "pose_jacobian_velocity",
    "jacobian_dot_times_qd",
    "mass_matrix",
    "coriolis_times_qd",
    "gravity_torque",
    "kinetic_energy",
    "potential_energy",
    "inverse_kinematics",
    "solve_small",
    "dls_solve_transpose",
]

STANDARD_GRAVITY_MPS2 = 9.81
_mul = operator.mul


@dataclass(frozen=True)
class ArmGeometry:
    """Geometry and mass distribution of a planar arm with n = 1..3 links.

    link_length_m, link_mass_kg, tip_mass_kg: one entry per link (tip masses may be 0).
    gravity_mps2: gravity vector (gx, gy) in the arm's plane, e.g. (0.0, -9.81) for a vertical
    plane, (0.0, 0.0) for a horizontal one.
    """

    link_length_m: tuple
    link_mass_kg: tuple
    tip_mass_kg: tuple
    gravity_mps2: tuple = (0.0, -STANDARD_GRAVITY_MPS2)

    def __post_init__(self) -> None:
        # Normalise to tuples of floats once, so the hot paths never convert.
        lengths = tuple(float(v) for v in self.link_length_m)
        masses = tuple(float(v) for v in self.link_mass_kg)
        tips = tuple(float(v) for v in self.tip_mass_kg)
        gravity = tuple(float(v) for v in self.gravity_mps2)
        n = len(lengths)
        if not 1 <= n <= 3:
            raise ValueError(f"a planar arm here has 1..3 links, got {n}")
        if len(masses) != n or len(tips) != n:
            raise ValueError("link_length_m, link_mass_kg and tip_mass_kg need one entry per link")
        if len(gravity) != 2:
            raise ValueError("gravity_mps2 is a 2-vector (gx, gy) in the arm's plane")
        if any(not v > 0.0 for v in lengths):
            raise ValueError("link lengths must be positive")
        if any(v < 0.0 for v in masses + tips):
            raise ValueError("masses must be non-negative")
        object.__setattr__(self, "link_length_m", lengths)
        object.__setattr__(self, "link_mass_kg", masses)
        object.__setattr__(self, "tip_mass_kg", tips)
        object.__setattr__(self, "gravity_mps2", gravity)

    @property
    def n(self) -> int:
        """Number of joints (= links)."""
        return len(self.link_length_m)

    @property
    def task_dim(self) -> int:
        """Task-space dimension: 2 for (x, y), 3 for (x, y, phi)."""
        return 3 if len(self.link_length_m) == 3 else 2


def _abs_angles(q) -> list:
    """Absolute link angles a_i = q_0 + ... + q_i."""
    out = []
    acc = 0.0
    for qi in q:
        acc += qi
        out.append(acc)
    return out


def _bodies(geom: ArmGeometry, q):
    """Points carrying mass: (link index, position x, y, mass, rotational inertia about CoM).

    Also returns the joint positions p_0..p_{n-1} (p_0 = origin) and the cos/sin of the absolute
    link angles, which every caller needs as well.
    """
    lengths = geom.link_length_m
    a = _abs_angles(q)
    cs = [math.cos(ai) for ai in a]
    sn = [math.sin(ai) for ai in a]
    joints_x = [0.0]
    joints_y = [0.0]
    bodies = []
    px = 0.0
    py = 0.0
    for i in range(len(lengths)):
        li = lengths[i]
        m_rod = geom.link_mass_kg[i]
        if m_rod > 0.0:
            bodies.append((i, px + 0.5 * li * cs[i], py + 0.5 * li * sn[i], m_rod, m_rod * li * li / 12.0))
        px += li * cs[i]
        py += li * sn[i]
        m_tip = geom.tip_mass_kg[i]
        if m_tip > 0.0:
            bodies.append((i, px, py, m_tip, 0.0))
        joints_x.append(px)
        joints_y.append(py)
    return bodies, joints_x, joints_y, cs, sn


def forward_kinematics(geom: ArmGeometry, q) -> tuple:
    """Tip pose: (x, y) in m for n <= 2, (x, y, phi) with phi in rad (absolute) for n = 3."""
    lengths = geom.link_length_m
    x = 0.0
    y = 0.0
    a = 0.0
    for i in range(len(lengths)):
        a += q[i]
        x += lengths[i] * math.cos(a)
        y += lengths[i] * math.sin(a)
    if len(lengths) == 3:
        return (x, y, a)
    return (x, y)


def jacobian(geom: ArmGeometry, q) -> tuple:
    """Task Jacobian dz/dq as a tuple of rows (2 x n, or 3 x 3 with the phi row all ones)."""
    lengths = geom.link_length_m
    n = len(lengths)
    a = _abs_angles(q)
    # Contribution of each link to the tip, summed from the tip inwards: column j collects
    # links j..n-1 because joint j turns all of them.
    lx = [lengths[i] * math.cos(a[i]) for i in range(n)]
    ly = [lengths[i] * math.sin(a[i]) for i in range(n)]
    row_x = [0.0] * n
    row_y = [0.0] * n
    sx = 0.0
    sy = 0.0
    for j in range(n - 1, -1, -1):
        sx += lx[j]
        sy += ly[j]
        row_x[j] = -sy
        row_y[j] = sx
    if n == 3:
        return (tuple(row_x), tuple(row_y), (1.0, 1.0, 1.0))
    return (tuple(row_x), tuple(row_y))


def pose_jacobian_velocity(geom: ArmGeometry, q, qd) -> tuple:
    """(forward_kinematics(q), jacobian(q), J(q) q_d) in one pass: the controller needs all three
    every cycle and the link angles' cos/sin once. The same values as the three separately
    (for 2 joints computed here directly, otherwise by the three calls)."""
    lengths = geom.link_length_m
    if len(lengths) == 3:
        return _pose_jacobian_velocity_3(lengths, q, qd)
    if len(lengths) != 2:
        jac = jacobian(geom, q)
        return forward_kinematics(geom, q), jac, tuple([sum(map(_mul, row, qd)) for row in jac])
    l0, l1 = lengths
    a1 = q[0] + q[1]
    lx0 = l0 * math.cos(q[0])
    ly0 = l0 * math.sin(q[0])
    lx1 = l1 * math.cos(a1)
    ly1 = l1 * math.sin(a1)
    j00 = -(ly1 + ly0)
    j01 = -ly1
    j10 = lx1 + lx0
    j11 = lx1
    return (lx0 + lx1, ly0 + ly1), ((j00, j01), (j10, j11)), (j00 * qd[0] + j01 * qd[1], j10 * qd[0] + j11 * qd[1])


def _pose_jacobian_velocity_3(lengths, q, qd) -> tuple:
    # the 3-joint case written out (~1.5 us instead of ~6 us for the three calls); the sums run in
    # the order of forward_kinematics (base outwards) and jacobian (tip inwards): the same values
    # (J q_d to the last bit on Python 3.11; from 3.12 on, sum() compensates and may differ there)
    l0, l1, l2 = lengths
    a0 = 0.0 + q[0]
    a1 = a0 + q[1]
    a2 = a1 + q[2]
    lx0, ly0 = l0 * math.cos(a0), l0 * math.sin(a0)
    lx1, ly1 = l1 * math.cos(a1), l1 * math.sin(a1)
    lx2, ly2 = l2 * math.cos(a2), l2 * math.sin(a2)
    sx2, sy2 = lx2, ly2
    sx1, sy1 = sx2 + lx1, sy2 + ly1
    sx0, sy0 = sx1 + lx0, sy1 + ly0
    row_x = (-sy0, -sy1, -sy2)
    row_y = (sx0, sx1, sx2)
    z = (0.0 + lx0 + lx1 + lx2, 0.0 + ly0 + ly1 + ly2, a2)
    v0, v1, v2 = qd[0], qd[1], qd[2]
    zd = (
        0.0 + -sy0 * v0 + -sy1 * v1 + -sy2 * v2,
        0.0 + sx0 * v0 + sx1 * v1 + sx2 * v2,
        0.0 + v0 + v1 + v2,
    )
    return z, (row_x, row_y, (1.0, 1.0, 1.0)), zd


def jacobian_dot_times_qd(geom: ArmGeometry, q, qd) -> tuple:
    """J_dot(q, q_d) q_d: the task acceleration at q_dd = 0 (centripetal part), task-space tuple.

    For a planar chain the tip acceleration with q_dd = 0 is -sum_i l_i * w_i^2 * u(a_i), with w_i
    the absolute angular rate of link i and u(a) = (cos a, sin a); phi_dd has no such term.
    """
    lengths = geom.link_length_m
    n = len(lengths)
    a = 0.0
    w = 0.0
    ax = 0.0
    ay = 0.0
    for i in range(n):
        a += q[i]
        w += qd[i]
        k = lengths[i] * w * w
        ax -= k * math.cos(a)
        ay -= k * math.sin(a)
    if n == 3:
        return (ax, ay, 0.0)
    return (ax, ay)


def mass_matrix(geom: ArmGeometry, q) -> tuple:
    """Link-side mass matrix M(q), n x n tuple of tuples (symmetric positive definite).

    M = sum over mass points b of m_b * J_b^T J_b + I_b * Jw_b^T Jw_b. For a point P on link i,
    column j <= i of its Jacobian is z x (P - p_j), so the entry (j, k) is m (P - p_j).(P - p_k);
    the rotational Jacobian of link i is ones for j <= i.
    """
    n = geom.n
    bodies, jx, jy, _, _ = _bodies(geom, q)
    m = [[0.0] * n for _ in range(n)]
    for (i, px, py, mass, inertia) in bodies:
        rx = [px - jx[j] for j in range(i + 1)]
        ry = [py - jy[j] for j in range(i + 1)]
        for j in range(i + 1):
            for k in range(j, i + 1):
                m[j][k] += mass * (rx[j] * rx[k] + ry[j] * ry[k]) + inertia
    for j in range(n):
        for k in range(j):
            m[j][k] = m[k][j]
    return tuple(tuple(row) for row in m)


def coriolis_times_qd(geom: ArmGeometry, q, qd) -> tuple:
    """Velocity-product torques C(q, q_d) q_d, tuple of n.

    Uses sum_b m_b J_b^T (J_b_dot q_d): exact for point masses, and the rods' rotational inertia
    adds nothing because their angular Jacobians are constant in a planar chain.
    """
    n = geom.n
    bodies, jx, jy, cs, sn = _bodies(geom, q)
    lengths = geom.link_length_m
    # Centripetal acceleration of joint i's position (q_dd = 0): accumulate link by link.
    w_abs = []
    acc = 0.0
    for i in range(n):
        acc += qd[i]
        w_abs.append(acc)
    joint_ax = [0.0]
    joint_ay = [0.0]
    for i in range(n):
        k = lengths[i] * w_abs[i] * w_abs[i]
        joint_ax.append(joint_ax[-1] - k * cs[i])
        joint_ay.append(joint_ay[-1] - k * sn[i])
    out = [0.0] * n
    for (i, px, py, mass, _inertia) in bodies:
        # Fraction of link i between joint i and the point (0.5 for a rod, 1 for the tip mass).
        frac_x = px - jx[i]
        frac_y = py - jy[i]
        w2 = w_abs[i] * w_abs[i]
        ax = joint_ax[i] - w2 * frac_x
        ay = joint_ay[i] - w2 * frac_y
        for j in range(i + 1):
            # (z x r) . a with r = P - p_j
            out[j] += mass * (-(py - jy[j]) * ax + (px - jx[j]) * ay)
    return tuple(out)


def gravity_torque(geom: ArmGeometry, q) -> tuple:
    """Gravity torque g(q) = dV/dq (the torque the drives must supply to hold the arm), tuple of n."""
    n = geom.n
    gx, gy = geom.gravity_mps2
    if gx == 0.0 and gy == 0.0:
        return (0.0,) * n
    if n == 2:
        return _gravity_two_links(geom, q, gx, gy)
    return _gravity_general(geom, q, gx, gy)


def _gravity_two_links(geom: ArmGeometry, q, gx: float, gy: float) -> tuple:
    # the general pass's arithmetic for 2 links, written out in its order (bodies: rod 1, tip 1,
    # rod 2, tip 2; joint 1 then joint 2): the same bits, without its lists (~3x faster; the PD
    # and hold laws call it every cycle)
    l0, l1 = geom.link_length_m
    m0, m1 = geom.link_mass_kg
    t0, t1 = geom.tip_mass_kg
    a0 = 0.0 + q[0]
    a1 = a0 + q[1]
    c0, s0, c1, s1 = math.cos(a0), math.sin(a0), math.cos(a1), math.sin(a1)
    x1 = 0.0 + l0 * c0  # joint 2
    y1 = 0.0 + l0 * s0
    g0 = 0.0
    g1 = 0.0
    if m0 > 0.0:
        bx, by = 0.0 + 0.5 * l0 * c0, 0.0 + 0.5 * l0 * s0
        g0 -= m0 * (-(by - 0.0) * gx + (bx - 0.0) * gy)
    if t0 > 0.0:
        g0 -= t0 * (-(y1 - 0.0) * gx + (x1 - 0.0) * gy)
    if m1 > 0.0:
        bx, by = x1 + 0.5 * l1 * c1, y1 + 0.5 * l1 * s1
        g0 -= m1 * (-(by - 0.0) * gx + (bx - 0.0) * gy)
        g1 -= m1 * (-(by - y1) * gx + (bx - x1) * gy)
    if t1 > 0.0:
        bx, by = x1 + l1 * c1, y1 + l1 * s1
        g0 -= t1 * (-(by - 0.0) * gx + (bx - 0.0) * gy)
        g1 -= t1 * (-(by - y1) * gx + (bx - x1) * gy)
    return (g0, g1)


def _gravity_general(geom: ArmGeometry, q, gx: float, gy: float) -> tuple:
    n = geom.n
    bodies, jx, jy, _, _ = _bodies(geom, q)
    out = [0.0] * n
    for (i, px, py, mass, _inertia) in bodies:
        for j in range(i + 1):
            # V = -m g.P, dP/dq_j = z x (P - p_j) = (-(py - y_j), px - x_j)
            out[j] -= mass * (-(py - jy[j]) * gx + (px - jx[j]) * gy)
    return tuple(out)


def kinetic_energy(geom: ArmGeometry, q, qd) -> float:
    """Link kinetic energy 0.5 q_d^T M q_d in J (rotors excluded)."""
    m = mass_matrix(geom, q)
    n = len(qd)
    return 0.5 * sum(qd[j] * m[j][k] * qd[k] for j in range(n) for k in range(n))


def potential_energy(geom: ArmGeometry, q) -> float:
    """Gravity potential energy -sum m g.P in J (zero at the origin height)."""
    gx, gy = geom.gravity_mps2
    bodies, _, _, _, _ = _bodies(geom, q)
    return -sum(mass * (gx * px + gy * py) for (_i, px, py, mass, _inertia) in bodies)


# ----------------------------------------------------------------------------------------------
# Small linear algebra


def solve_small(a, b) -> tuple:
    """Solve A x = b for n <= 3 (works for any small n) by Gaussian elimination, partial pivoting.

    Raises ZeroDivisionError when A is singular to working precision (a pivot below 1e-13 of the
    largest entry): a silently huge answer is worse than an error the caller can damp.
    """
    n = len(b)
    m = [list(map(float, a[i])) + [float(b[i])] for i in range(n)]
    tiny = 1e-13 * max(abs(v) for row in m for v in row[:n])
    for col in range(n):
        piv = max(range(col, n), key=lambda r: abs(m[r][col]))
        if abs(m[piv][col]) <= tiny:
            raise ZeroDivisionError("singular matrix in solve_small")
        if piv != col:
            m[col], m[piv] = m[piv], m[col]
        inv = 1.0 / m[col][col]
        row_c = m[col]
        for r in range(col + 1, n):
            f = m[r][col] * inv
            if f != 0.0:
                row_r = m[r]
                for c in range(col, n + 1):
                    row_r[c] -= f * row_c[c]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        s = m[r][n]
        for c in range(r + 1, n):
            s -= m[r][c] * x[c]
        x[r] = s / m[r][r]
    return tuple(x)


def dls_solve_transpose(jac, tau, damping: float, manipulability_threshold: float = 0.0) -> tuple:
    """Damped least-squares solution f of J^T f = tau (f = J^-T tau when J is square and regular).

    jac: m x n rows (as returned by jacobian), tau: n joint torques; returns the m task forces.
    Solves (J J^T + lam^2 I) f = J tau, the minimiser of |J^T f - tau|^2 + lam^2 |f|^2, so near
    a singularity the force stays bounded instead of blowing up.

    damping: lam (units of J, m for the position rows). With manipulability_threshold w0 > 0 the
    damping fades in only near singularities: lam^2 = damping^2 * (1 - (w/w0)^2) for w < w0 and 0
    otherwise, w = sqrt(det(J J^T)); then a regular pose gets the exact J^-T tau. A 1-joint arm
    (J is 2 x 1, J J^T of rank 1) needs damping > 0: it then returns the minimum-norm force.
    """
    mrows = len(jac)
    n = len(tau)
    jjt = [[sum(jac[r][k] * jac[c][k] for k in range(n)) for c in range(mrows)] for r in range(mrows)]
    lam2 = damping * damping
    if manipulability_threshold > 0.0:
        lam2 = dls_damping_sq(_det_small(jjt), damping, manipulability_threshold)
    for r in range(mrows):
        jjt[r][r] += lam2
    rhs = [sum(jac[r][k] * tau[k] for k in range(n)) for r in range(mrows)]
    return solve_small(jjt, rhs)


def dls_damping_sq(det_jjt: float, damping: float, manipulability_threshold: float) -> float:
    """lam^2 of dls_solve_transpose at det(J J^T) = det_jjt: damping^2 (1 - (w/w0)^2) below the
    manipulability w0 (w = sqrt(det_jjt)), 0 at or above it."""
    w = math.sqrt(det_jjt) if det_jjt > 0.0 else 0.0
    if w >= manipulability_threshold:
        return 0.0
    ratio = w / manipulability_threshold
    return damping * damping * (1.0 - ratio * ratio)


def _det_small(a) -> float:
    n = len(a)
    if n == 1:
        return a[0][0]
    if n == 2:
        return a[0][0] * a[1][1] - a[0][1] * a[1][0]
    return (
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    )


# ----------------------------------------------------------------------------------------------
# Inverse kinematics


_TWO_PI = 2.0 * math.pi


def _nearest_branch(angle: float, reference: float) -> float:
    """angle + 2*pi*k closest to reference: keep joint angles continuous with the guess."""
    return angle + _TWO_PI * round((reference - angle) / _TWO_PI)


def _ik_two_link(l1: float, l2: float, x: float, y: float, q1_guess: float, q2_guess: float):
    """Closed-form 2-link IK; elbow branch = sign of sin(q2_guess); targets out of reach are
    projected onto the workspace boundary (fully stretched or folded) along the same bearing."""
    r2 = x * x + y * y
    c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if c2 > 1.0:
        c2 = 1.0
    elif c2 < -1.0:
        c2 = -1.0
    s2 = math.sqrt(1.0 - c2 * c2)
    if math.sin(q2_guess) < 0.0:
        s2 = -s2
    q2 = math.atan2(s2, c2)
    q1 = math.atan2(y, x) - math.atan2(l2 * s2, l1 + l2 * c2)
    # _nearest_branch of both, written out (this runs every control cycle)
    return (q1 + _TWO_PI * round((q1_guess - q1) / _TWO_PI), q2 + _TWO_PI * round((q2_guess - q2) / _TWO_PI))


def inverse_kinematics(
    geom: ArmGeometry,
    z,
    q_guess,
) -> tuple:
    """Joint angles reaching task pose z, continuous with q_guess.

    n = 1: q = atan2(y, x) (the radius is not reachable in general; only the bearing is used).
    n = 2: closed form, elbow branch of q_guess, out-of-reach targets on the workspace boundary.
    n = 3, z = (x, y, phi): closed form through the wrist, the tip pulled back along phi by the
    last link; the wrist is the 2-link case (same elbow branch and boundary projection) and
    q3 = phi - q1 - q2. (Levenberg-Marquardt from q_guess gave the same angles to 1e-12 away from
    singularities at ~30x the cost: it was most of a 3-joint control cycle.)
    The returned angles are the 2*pi branch nearest to q_guess.
    """
    lengths = geom.link_length_m
    n = len(lengths)
    if n == 1:
        return (_nearest_branch(math.atan2(z[1], z[0]), q_guess[0]),)
    if n == 2:
        return _ik_two_link(lengths[0], lengths[1], z[0], z[1], q_guess[0], q_guess[1])
    phi = z[2]
    l3 = lengths[2]
    q1, q2 = _ik_two_link(
        lengths[0], lengths[1], z[0] - l3 * math.cos(phi), z[1] - l3 * math.sin(phi), q_guess[0], q_guess[1]
    )
    return (q1, q2, _nearest_branch(phi - q1 - q2, q_guess[2]))
