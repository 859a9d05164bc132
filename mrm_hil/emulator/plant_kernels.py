"""The emulated arm's physics, compiled (numba, @njit(cache=True), allocation-free): the right-hand
side of the coupled link and motor equations, the stick-slip friction modes, the Dahl hysteresis
step, the brakes and the RK4 sub-steps (plant.py says what they model and why; its Plant class
packs the parameters into the arrays below and calls _advance).
"""

from __future__ import annotations

import math

from numba import njit

from mrm_hil.emulator.human import limb_force, time_terms

# Per-joint parameter columns of the packed array jp[i, :].
_GAMMA, _KF0, _CF, _KW0, _CW, _IM, _B, _FC, _FS, _FTAU, _BLINK, _DT, _HYST, _SIGMA = range(14)
_KEA, _KEP, _BRAKE, _L, _M, _MT, _TCAP, _SCAP, _DCAP, _KCAP, _UCAP = range(14, 25)
_NJ = 25
# Global parameters gp[:].
_GX, _GY, _SUB, _VBAND, _TSTICK, _ENG_DELAY, _REL_DELAY, _HUMAN_ON = range(8)
_NG = 8
# Columns of the per-joint auxiliary state aux[i, :].
_A_SWARM, _A_BCMD, _A_BTCHG, _A_BACT, _A_MODE, _A_SIGN = range(6)
_NA = 6
# Columns of the per-joint outputs out[i, :] (written by every right-hand-side evaluation).
_O_TAUF, _O_TAUEL, _O_DTH, _O_FREQ = range(4)
_NO = 4
# Rows of the per-joint workspace wk[:, i] used inside the right-hand side.
_W_CQD, _W_G, _W_B, _W_P, _W_R, _W_QDD, _W_JX, _W_JY, _W_PX, _W_PY, _W_JAX, _W_JAY, _W_WABS, _W_RATIO, _W_F = range(15)
_NW = 15

_MODE_SLIP = 0.0
_MODE_STUCK = 1.0
_HYST_SIGN_EPS_RAD_S = 1e-6


# ---------------------------------------------------------------------------------------------
# Compiled core


@njit(cache=True)
def _tau_el(dth, jp, i, s_warm):
    """Elastic torque (N·m) for torsion dth of joint i: exact inverse of the compliance law.

    Newton on s = arctan(c_f tau) (the law is nearly linear in s), warm-started from s_warm,
    bracketed and falling back to bisection; linear continuation beyond the torque cap.
    Returns (tau, s) with s >= 0 the solved |s| for the next warm start.
    """
    gamma = jp[i, _GAMMA]
    cf = jp[i, _CF]
    ck = cf * jp[i, _KF0]
    w_max = 1.0 / (gamma * jp[i, _CW] * jp[i, _KW0])
    target = abs(dth)
    sgn = 1.0 if dth >= 0.0 else -1.0
    if target >= jp[i, _DCAP]:
        return sgn * (jp[i, _TCAP] + jp[i, _KCAP] * (target - jp[i, _DCAP])), jp[i, _SCAP]
    if target == 0.0:
        return 0.0, 0.0
    lo = ck * (target - w_max)
    if lo < 0.0:
        lo = 0.0
    hi = ck * target
    if hi > jp[i, _SCAP]:
        hi = jp[i, _SCAP]
    s = s_warm
    if not (lo <= s <= hi):
        s = 0.5 * (lo + hi)
    inv_cf_gamma = 1.0 / (cf * gamma)
    wave_gain = 1.0 / (gamma * gamma * jp[i, _KW0] * cf)
    cw = jp[i, _CW]
    tan_s = math.tan(s)
    for _ in range(60):
        e = math.exp(-cw * tan_s * inv_cf_gamma)
        g = s / ck + (1.0 - e) * w_max - target
        if g > 0.0:
            hi = s
        else:
            lo = s
        sec2 = 1.0 + tan_s * tan_s
        step = g / (1.0 / ck + e * sec2 * wave_gain)
        s_new = s - step
        if abs(step) < 1e-9 and lo <= s_new <= hi:
            # Converged: the next step would be O(step^2) ~ 1e-18. Update tan to first order
            # (exact to O(step^2)) instead of paying for another tan().
            return sgn * (tan_s - sec2 * step) / cf, s_new
        if not (lo < s_new < hi):
            s_new = 0.5 * (lo + hi)
        s = s_new
        tan_s = math.tan(s)
        if hi - lo <= 1e-15 * hi:
            break
    return sgn * tan_s / cf, s


@njit(cache=True)
def _spring_energy(dth, jp, i):
    """Potential energy of joint i's drive at torsion dth (J): integral of tau_el d dtheta."""
    tau, _s = _tau_el(dth, jp, i, 0.0)
    t = abs(tau)
    x = abs(dth)
    extra = 0.0
    if x >= jp[i, _DCAP]:
        # linear continuation: energy at the cap plus the trapezoid beyond it
        extra = jp[i, _TCAP] * (x - jp[i, _DCAP]) + 0.5 * jp[i, _KCAP] * (x - jp[i, _DCAP]) ** 2
        return jp[i, _UCAP] + extra
    return t * x - _complementary(t, jp, i)


@njit(cache=True)
def _complementary(t, jp, i):
    """Integral of dtheta(tau) d tau from 0 to t >= 0 (closed form, as compliance.complementary_energy_j)."""
    c = jp[i, _CF]
    gamma = jp[i, _GAMMA]
    flex = (t * math.atan(c * t) - math.log1p((c * t) ** 2) / (2.0 * c)) / (c * jp[i, _KF0])
    a = jp[i, _CW] / gamma
    wave = (t + math.expm1(-a * t) / a) / (gamma * jp[i, _CW] * jp[i, _KW0])
    return flex + wave


@njit(cache=True)
def _link_terms(n, x, jp, gp, mm, wk):
    """Rigid-body terms at state x: mm <- M(q); wk rows <- C q_d, g(q), tip Jacobian, joint positions.

    Same model as model/kinematics.py (rods at l/2 with m l^2/12, tip point masses), written
    allocation-free for the compiled sub-step. Returns the tip position and velocity.
    """
    gx = gp[_GX]
    gy = gp[_GY]
    a = 0.0
    w = 0.0
    px = 0.0
    py = 0.0
    jax = 0.0
    jay = 0.0
    for i in range(n):
        wk[_W_CQD, i] = 0.0
        wk[_W_G, i] = 0.0
        for k in range(n):
            mm[i, k] = 0.0
    for i in range(n):
        a += x[i]
        w += x[n + i]
        c = math.cos(a)
        s = math.sin(a)
        li = jp[i, _L]
        wk[_W_PX, i] = px
        wk[_W_PY, i] = py
        wk[_W_JAX, i] = jax
        wk[_W_JAY, i] = jay
        wk[_W_WABS, i] = w
        w2 = w * w
        for body in range(2):
            if body == 0:
                mass = jp[i, _M]
                inertia = mass * li * li / 12.0
                frac = 0.5
            else:
                mass = jp[i, _MT]
                inertia = 0.0
                frac = 1.0
            if mass == 0.0:
                continue
            bx = px + frac * li * c
            by = py + frac * li * s
            # centripetal acceleration of the mass point at q_dd = 0
            ax = jax - w2 * frac * li * c
            ay = jay - w2 * frac * li * s
            for j in range(i + 1):
                rxj = bx - wk[_W_PX, j]
                ryj = by - wk[_W_PY, j]
                wk[_W_CQD, j] += mass * (-ryj * ax + rxj * ay)
                wk[_W_G, j] -= mass * (-ryj * gx + rxj * gy)
                for k in range(j, i + 1):
                    mm[j, k] += mass * (rxj * (bx - wk[_W_PX, k]) + ryj * (by - wk[_W_PY, k])) + inertia
        px += li * c
        py += li * s
        jax -= w2 * li * c
        jay -= w2 * li * s
    for j in range(n):
        for k in range(j):
            mm[j, k] = mm[k, j]
    zdx = 0.0
    zdy = 0.0
    for j in range(n):
        wk[_W_JX, j] = -(py - wk[_W_PY, j])
        wk[_W_JY, j] = px - wk[_W_PX, j]
        zdx += wk[_W_JX, j] * x[n + j]
        zdy += wk[_W_JY, j] * x[n + j]
    return px, py, zdx, zdy, a, w


@njit(cache=True)
def _solve_spd(n, a, b, out):
    """out <- A^-1 b for small symmetric positive definite A (Gaussian elimination, no pivoting:
    SPD matrices need none). A and b are overwritten."""
    for col in range(n):
        inv = 1.0 / a[col, col]
        for r in range(col + 1, n):
            f = a[r, col] * inv
            for c in range(col, n):
                a[r, c] -= f * a[col, c]
            b[r] -= f * b[col]
    for r in range(n - 1, -1, -1):
        s = b[r]
        for c in range(r + 1, n):
            s -= a[r, c] * out[c]
        out[r] = s / a[r, r]


@njit(cache=True)
def _rhs(x, dx, tau_m, jp, gp, ht, aux, out, fh, mm, am, bv, wk, decide):
    """State derivative dx at state x; ht = the human's time terms (x_Hd, y_Hd, G_H, C_H) at the
    stage time. With decide, first chooses each rotor's stick/slip mode (aux[:, _A_MODE],
    aux[:, _A_SIGN]); otherwise uses the modes held for the sub-step."""
    n = x.shape[0] // 5
    zx, zy, zdx, zdy, _phi, _phid = _link_terms(n, x, jp, gp, mm, wk)
    fx = 0.0
    fy = 0.0
    if gp[_HUMAN_ON] > 0.0:
        fx, fy = limb_force(ht[0], ht[1], ht[2], ht[3], zx, zy, zdx, zdy)
    fh[0] = fx
    fh[1] = fy
    for i in range(n):
        q = x[i]
        qd = x[n + i]
        th = x[2 * n + i]
        thd = x[3 * n + i]
        zh = x[4 * n + i]
        gamma = jp[i, _GAMMA]
        ratio = 1.0 / gamma
        dth = th / gamma - q
        kea = jp[i, _KEA]
        if kea != 0.0:
            ang = 2.0 * th + jp[i, _KEP]
            dth += kea * math.sin(ang)
            ratio += 2.0 * kea * math.cos(ang)
        dthd = thd * ratio - qd
        tau_el, s = _tau_el(dth, jp, i, aux[i, _A_SWARM])
        aux[i, _A_SWARM] = s
        dx[4 * n + i] = 0.0  # z moves in _advance's exact step (see the module docstring)
        tau_f = tau_el + jp[i, _DT] * dthd + zh
        out[i, _O_TAUF] = tau_f
        out[i, _O_TAUEL] = tau_el
        out[i, _O_DTH] = dth
        wk[_W_RATIO, i] = ratio
        # motor-side net torque without friction and brake
        wk[_W_P, i] = tau_m[i] - ratio * tau_f
        # link-side right-hand side without the rotor reactions
        wk[_W_B, i] = (tau_f + wk[_W_JX, i] * fx + wk[_W_JY, i] * fy - wk[_W_CQD, i] - wk[_W_G, i]
                       - jp[i, _BLINK] * qd)
        dx[i] = qd
        dx[2 * n + i] = thd
    vband = gp[_VBAND]
    if decide:
        for i in range(n):
            cap = jp[i, _FC] + jp[i, _FS] + aux[i, _A_BACT] * jp[i, _BRAKE]
            v = x[3 * n + i] / jp[i, _GAMMA]
            if abs(v) > vband:
                aux[i, _A_MODE] = _MODE_SLIP
                aux[i, _A_SIGN] = 1.0 if v > 0.0 else -1.0
            elif cap > 0.0:
                aux[i, _A_MODE] = _MODE_STUCK
                aux[i, _A_SIGN] = 0.0
            else:
                aux[i, _A_MODE] = _MODE_SLIP
                aux[i, _A_SIGN] = 0.0
    # Friction of slipping rotors (sign held for the sub-step).
    for i in range(n):
        if aux[i, _A_MODE] == _MODE_SLIP:
            v = x[3 * n + i] / jp[i, _GAMMA]
            sg = aux[i, _A_SIGN]
            coul = jp[i, _FC] + jp[i, _FS] * math.exp(-jp[i, _FTAU] * v * v) + aux[i, _A_BACT] * jp[i, _BRAKE]
            wk[_W_F, i] = jp[i, _B] * v + coul * sg
    tstick = gp[_TSTICK]
    for _attempt in range(n + 1):
        # Assemble (M + sum_stuck I_m S_i^T S_i) q_dd = b - sum_free S_i^T R_i - sum_stuck S_i^T I_m a_i
        for j in range(n):
            bv[j] = wk[_W_B, j]
            for k in range(n):
                am[j, k] = mm[j, k]
        for i in range(n):
            im = jp[i, _IM]
            if aux[i, _A_MODE] == _MODE_STUCK:
                rel = -x[3 * n + i] / tstick
                for j in range(i):
                    bv[j] -= im * rel
                    for k in range(i):
                        am[j, k] += im
            else:
                r = wk[_W_P, i] - wk[_W_F, i]
                wk[_W_R, i] = r
                for j in range(i):
                    bv[j] -= r
        qdd = wk[_W_QDD]
        _solve_spd(n, am, bv, qdd)
        changed = False
        sq = 0.0
        for i in range(n):
            im = jp[i, _IM]
            if aux[i, _A_MODE] == _MODE_STUCK:
                rel = -x[3 * n + i] / tstick
                f_req = wk[_W_P, i] - im * (rel + sq)
                out[i, _O_FREQ] = f_req
                dx[3 * n + i] = rel
                if decide:
                    cap = jp[i, _FC] + jp[i, _FS] + aux[i, _A_BACT] * jp[i, _BRAKE]
                    if abs(f_req) > cap:
                        # The friction (and brake) cannot hold: slip in the direction of the net torque.
                        aux[i, _A_MODE] = _MODE_SLIP
                        sg = 1.0 if f_req > 0.0 else -1.0
                        aux[i, _A_SIGN] = sg
                        v = x[3 * n + i] / jp[i, _GAMMA]
                        wk[_W_F, i] = jp[i, _B] * v + cap * sg
                        changed = True
            else:
                out[i, _O_FREQ] = wk[_W_F, i]
                dx[3 * n + i] = wk[_W_R, i] / im - sq
            sq += qdd[i]
        for i in range(n):
            dx[n + i] = qdd[i]
        if not changed:
            break


@njit(cache=True)
def _torsion(x, i, n, jp):
    th = x[2 * n + i]
    dth = th / jp[i, _GAMMA] - x[i]
    kea = jp[i, _KEA]
    if kea != 0.0:
        dth += kea * math.sin(2.0 * th + jp[i, _KEP])
    return dth


@njit(cache=True)
def _hysteresis_step(x0, x, i, n, jp, h):
    """Dahl state over one sub-step, exact for the sub-step's constant twist rate."""
    hyst = jp[i, _HYST]
    z0 = x0[4 * n + i]
    if hyst <= 0.0:
        x[4 * n + i] = z0
        return
    twist = _torsion(x, i, n, jp) - _torsion(x0, i, n, jp)
    a = jp[i, _SIGMA] * twist
    b = a * math.tanh(twist / (h * _HYST_SIGN_EPS_RAD_S)) / hyst  # >= 0
    if b > 1e-9:
        e = math.exp(-b)
        x[4 * n + i] = z0 * e + a * (1.0 - e) / b
    else:
        x[4 * n + i] = z0 * (1.0 - b) + a * (1.0 - 0.5 * b)


@njit(cache=True)
def _update_brakes(t, aux, gp, n):
    for i in range(n):
        cmd = aux[i, _A_BCMD]
        if cmd != aux[i, _A_BACT]:
            delay = gp[_ENG_DELAY] if cmd > 0.5 else gp[_REL_DELAY]
            if t >= aux[i, _A_BTCHG] + delay - 1e-12:
                aux[i, _A_BACT] = cmd


@njit(cache=True)
def _fill_time_terms(t, gp, hp, row):
    if gp[_HUMAN_ON] > 0.0:
        xd, yd, g, c = time_terms(t, hp)
        row[0] = xd
        row[1] = yd
        row[2] = g
        row[3] = c


@njit(cache=True)
def _advance(duration, tau_m, brake_cmd, x, tstate, jp, gp, hp, aux, out, fh, mm, am, bv, wk, stages, htab):
    """Integrate duration seconds with constant motor torques and brake commands (RK4 sub-steps)."""
    n = x.shape[0] // 5
    nx = x.shape[0]
    t0 = tstate[0]
    for i in range(n):
        if brake_cmd[i] != aux[i, _A_BCMD]:
            aux[i, _A_BCMD] = brake_cmd[i]
            aux[i, _A_BTCHG] = t0
    h_nom = gp[_SUB]
    steps = int(math.ceil(duration / h_nom - 1e-9))
    if steps < 1:
        steps = 1
    h = duration / steps
    k1 = stages[0]
    k2 = stages[1]
    k3 = stages[2]
    k4 = stages[3]
    xs = stages[4]
    x0 = stages[5]
    # The human's time terms at the sub-step's start, middle and end (the end is the next start).
    ht0 = htab[0]
    htm = htab[1]
    ht1 = htab[2]
    _fill_time_terms(t0, gp, hp, ht0)
    for step in range(steps):
        t = t0 + step * h
        _fill_time_terms(t + 0.5 * h, gp, hp, htm)
        _fill_time_terms(t0 + (step + 1) * h, gp, hp, ht1)
        _update_brakes(t, aux, gp, n)
        for j in range(nx):
            x0[j] = x[j]
        _rhs(x, k1, tau_m, jp, gp, ht0, aux, out, fh, mm, am, bv, wk, True)
        for j in range(nx):
            xs[j] = x0[j] + 0.5 * h * k1[j]
        _rhs(xs, k2, tau_m, jp, gp, htm, aux, out, fh, mm, am, bv, wk, False)
        for j in range(nx):
            xs[j] = x0[j] + 0.5 * h * k2[j]
        _rhs(xs, k3, tau_m, jp, gp, htm, aux, out, fh, mm, am, bv, wk, False)
        for j in range(nx):
            xs[j] = x0[j] + h * k3[j]
        _rhs(xs, k4, tau_m, jp, gp, ht1, aux, out, fh, mm, am, bv, wk, False)
        for j in range(nx):
            x[j] = x0[j] + (h / 6.0) * (k1[j] + 2.0 * (k2[j] + k3[j]) + k4[j])
        for i in range(n):
            _hysteresis_step(x0, x, i, n, jp, h)
        for i in range(n):
            sg = aux[i, _A_SIGN]
            cap = jp[i, _FC] + jp[i, _FS] + aux[i, _A_BACT] * jp[i, _BRAKE]
            if aux[i, _A_MODE] == _MODE_SLIP and sg != 0.0 and cap > 0.0:
                # A rotor that slipped against Coulomb friction and reversed within the sub-step
                # has stopped: put it at rest so the next sub-step decides stick or slip.
                if x[3 * n + i] * sg < 0.0 and x0[3 * n + i] * sg >= 0.0:
                    x[3 * n + i] = 0.0
        for j in range(4):
            ht0[j] = ht1[j]
    tstate[0] = t0 + duration
    _update_brakes(tstate[0], aux, gp, n)
    # Outputs (tau_f, f_h, ...) at the final state, and the modes the next sub-step starts from.
    _rhs(x, k1, tau_m, jp, gp, ht0, aux, out, fh, mm, am, bv, wk, True)


@njit(cache=True)
def _energy_parts(x, jp, gp, mm, wk, parts):
    """parts <- (kinetic energy of links and rotors, gravity potential, drive spring potential), J."""
    n = x.shape[0] // 5
    _link_terms(n, x, jp, gp, mm, wk)
    kin = 0.0
    for j in range(n):
        for k in range(n):
            kin += 0.5 * x[n + j] * mm[j, k] * x[n + k]
    sq = 0.0
    for i in range(n):
        # rotor i turns at theta_m_d_i relative to its housing on link i-1
        wr = x[3 * n + i] + sq
        kin += 0.5 * jp[i, _IM] * wr * wr
        sq += x[n + i]
    # gravity potential -sum m g.P, mass points as in _link_terms
    gx = gp[_GX]
    gy = gp[_GY]
    pot = 0.0
    a = 0.0
    px = 0.0
    py = 0.0
    for i in range(n):
        a += x[i]
        c = math.cos(a)
        s = math.sin(a)
        li = jp[i, _L]
        pot -= jp[i, _M] * (gx * (px + 0.5 * li * c) + gy * (py + 0.5 * li * s))
        px += li * c
        py += li * s
        pot -= jp[i, _MT] * (gx * px + gy * py)
    spring = 0.0
    for i in range(n):
        th = x[2 * n + i]
        dth = th / jp[i, _GAMMA] - x[i]
        if jp[i, _KEA] != 0.0:
            dth += jp[i, _KEA] * math.sin(2.0 * th + jp[i, _KEP])
        spring += _spring_energy(dth, jp, i)
    parts[0] = kin
    parts[1] = pot
    parts[2] = spring


@njit(cache=True)
def _dynamics_terms(x, jp, gp, mm, wk, cqd, g):
    """M(q), C(q, q_d) q_d and g(q) as the compiled plant sees them (for tests)."""
    n = x.shape[0] // 5
    _link_terms(n, x, jp, gp, mm, wk)
    for i in range(n):
        cqd[i] = wk[_W_CQD, i]
        g[i] = wk[_W_G, i]
