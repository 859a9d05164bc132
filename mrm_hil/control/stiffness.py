"""Drive stiffness identification from static holds (calibration): the low-torque stiffness per
joint (and c_f when the torque range resolves it) and the motor-to-link offset error."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from mrm_hil.model import compliance, kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry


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
