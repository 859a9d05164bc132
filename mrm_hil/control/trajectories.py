"""Joint-space reference trajectories for JointPD (joint_pd.py): a hold, a minimum-jerk move, a
sequence of waypoints (the calibration sweep's)."""

from __future__ import annotations

import abc
import itertools
from collections.abc import Sequence



class Trajectory(abc.ABC):
    """Joint reference as a function of time since its start: t -> (q, qd, qdd)."""

    @abc.abstractmethod
    def __call__(self, t_s: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]: ...

    @property
    @abc.abstractmethod
    def duration_s(self) -> float: ...


class HoldTrajectory(Trajectory):
    def __init__(self, q: Sequence[float]):
        self.q = tuple(float(v) for v in q)
        self._zero = (0.0,) * len(self.q)

    def __call__(self, t_s):
        return self.q, self._zero, self._zero

    @property
    def duration_s(self) -> float:
        return 0.0


class MinimumJerkTrajectory(Trajectory):
    """Quintic (minimum-jerk) move from q0 to q1 in duration_s, at rest at both ends."""

    def __init__(self, q0: Sequence[float], q1: Sequence[float], duration_s: float):
        if not duration_s > 0.0:
            raise ValueError("duration_s must be positive")
        self.q0 = tuple(float(v) for v in q0)
        self.q1 = tuple(float(v) for v in q1)
        self._T = float(duration_s)

    @property
    def duration_s(self) -> float:
        return self._T

    def __call__(self, t_s):
        T = self._T
        x = 0.0 if t_s <= 0.0 else (1.0 if t_s >= T else t_s / T)
        p = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)
        dp = 30.0 * x * x * (1.0 - x) * (1.0 - x) / T
        ddp = 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (T * T)
        d = [b - a for a, b in zip(self.q0, self.q1)]
        return (
            tuple(a + p * di for a, di in zip(self.q0, d)),
            tuple(dp * di for di in d),
            tuple(ddp * di for di in d),
        )


class WaypointTrajectory(Trajectory):
    """Minimum-jerk segments through waypoints; each segment's duration from a peak joint speed
    (minimum-jerk peak speed = 1.875 x mean), plus an optional dwell at every waypoint."""

    def __init__(self, waypoints: Sequence[Sequence[float]], max_speed_rad_s: float, dwell_s: float = 0.0,
                 min_segment_s: float = 0.2):
        if len(waypoints) < 1:
            raise ValueError("need at least one waypoint")
        if not max_speed_rad_s > 0.0:
            raise ValueError("max_speed_rad_s must be positive")
        self.waypoints = [tuple(float(v) for v in w) for w in waypoints]
        self.segments: list[tuple[float, float, MinimumJerkTrajectory | HoldTrajectory]] = []
        t = 0.0
        for a, b in zip(self.waypoints[:-1], self.waypoints[1:]):
            dist = max(abs(y - x) for x, y in zip(a, b))
            dur = max(min_segment_s, 1.875 * dist / max_speed_rad_s)
            self.segments.append((t, dur, MinimumJerkTrajectory(a, b, dur)))
            t += dur
            if dwell_s > 0.0:
                self.segments.append((t, dwell_s, HoldTrajectory(b)))
                t += dwell_s
        self._T = t
        self._end = HoldTrajectory(self.waypoints[-1])

    @property
    def duration_s(self) -> float:
        return self._T

    def __call__(self, t_s):
        for t0, dur, seg in self.segments:
            if t_s < t0 + dur:
                return seg(t_s - t0)
        return self._end(0.0)


def calibration_waypoints(
    q_min: Sequence[float], q_max: Sequence[float], lines_per_joint: int = 7, margin_rad: float = 0.05
) -> list[tuple[float, ...]]:
    """Waypoints of a raster sweep for the torque database: for each joint, lines across its range
    (both directions) at ``lines_per_joint`` levels of the other joints (2 joints: a boustrophedon
    along joint 0 at levels of joint 1, then along joint 1 at levels of joint 0)."""
    n = len(q_min)
    lo = [a + margin_rad for a in q_min]
    hi = [b - margin_rad for b in q_max]
    if any(h <= l for l, h in zip(lo, hi)):
        raise ValueError("joint ranges too small for the margin")
    levels = [[lo[d] + (hi[d] - lo[d]) * k / (lines_per_joint - 1) for k in range(lines_per_joint)] for d in range(n)]
    pts: list[tuple[float, ...]] = []
    for sweep in range(n):
        others = [d for d in range(n) if d != sweep]
        if not others:
            pts += [(lo[0],), (hi[0],), (lo[0],)]
            continue
        for combo in itertools.product(*[levels[d] for d in others]):
            base = [0.0] * n
            for d, val in zip(others, combo):
                base[d] = val
            for a, b in ((lo[sweep], hi[sweep]), (hi[sweep], lo[sweep])):
                p1 = list(base)
                p1[sweep] = a
                p2 = list(base)
                p2[sweep] = b
                pts += [tuple(p1), tuple(p2)]
    return pts
