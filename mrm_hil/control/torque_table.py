"""The offline torque table tau_db(q, sgn q_d) of the method (METHOD.md 4.2, Remark 1): the static
drive torque a calibration run records in position control without a human, on a grid over the
joint ranges, one table per direction of the joint's own velocity, blended across
|q_d| < blend_velocity_rad_s; multilinear interpolation in q; serializable (npz bytes) with the
profile hash it belongs to. DatabaseRecorder bins a calibration run's samples into one."""

from __future__ import annotations

import hashlib
import io
import math
from collections.abc import Sequence

import numpy as np
from numba import njit

from mrm_hil.model import kinematics
from mrm_hil.model.compliance import DriveParams
from mrm_hil.model.kinematics import ArmGeometry
from mrm_hil.errors import ConfigError

DB_FORMAT = "mrm-hil/torque-db"
DB_VERSION = 1


@njit(cache=True)
def multilinear_lookup(q, qd, q_min, inv_step, tops, strides, table_pos, table_neg, inv_blend):
    """TorqueDatabase.lookup: every joint's torque at q, multilinear in q over the grid cell (q
    outside the grid: the edge cell, clamped), the two direction tables blended by
    w = (1 + sat(q_d / blend))/2. Corners in mask order, weights multiplied joint 0 first."""
    n = q_min.shape[0]
    base = 0
    fraction = np.empty(n)
    for d in range(n):
        u = (q[d] - q_min[d]) * inv_step[d]
        top = tops[d]
        if u <= 0.0:
            i, w = 0, 0.0
        elif u >= top:
            i, w = top - 1, 1.0
        else:
            i = int(u)
            if i >= top:
                i = top - 1
            w = u - i
        base += i * strides[d]
        fraction[d] = w
    out = np.empty(n)
    for j in range(n):
        vp = 0.0
        vn = 0.0
        for mask in range(1 << n):
            off = base
            wt = 1.0
            for d in range(n):
                if mask >> (n - 1 - d) & 1:
                    off += strides[d]
                    wt *= fraction[d]
                else:
                    wt *= 1.0 - fraction[d]
            vp += wt * table_pos[j, off]
            vn += wt * table_neg[j, off]
        x = qd[j] * inv_blend
        x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
        out[j] = vn + (0.5 + 0.5 * x) * (vp - vn)
    return out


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
        # what the compiled lookup reads: the tables flat per joint, the grid as arrays
        step = [(hi - lo) / (m - 1) for lo, hi, m in zip(self.q_min, self.q_max, self.n_points)]
        strides = []
        acc = 1
        for m in reversed(self.n_points):
            strides.append(acc)
            acc *= m
        self._kernel_args = (
            np.array(self.q_min), np.array([1.0 / s for s in step]), np.array([m - 1 for m in self.n_points], np.int64),
            np.array(strides[::-1], np.int64), np.ascontiguousarray(tp.reshape(self.n, -1)),
            np.ascontiguousarray(tn.reshape(self.n, -1)), 1.0 / self.blend_velocity_rad_s,
        )

    # ------------------------------------------------------------------ lookup
    def grid_axes(self) -> list[np.ndarray]:
        return [np.linspace(lo, hi, m) for lo, hi, m in zip(self.q_min, self.q_max, self.n_points)]

    def lookup(self, q: Sequence[float], qd: Sequence[float]) -> tuple[float, ...]:
        """tau_db(q, q_d), N*m link side, one per joint."""
        if type(q) is not tuple:
            q = tuple([float(v) for v in q])
        if type(qd) is not tuple:
            qd = tuple([float(v) for v in qd])
        return tuple(multilinear_lookup(q, qd, *self._kernel_args).tolist())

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
