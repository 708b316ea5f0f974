"""Trajectory tracking in the loop: pure pursuit for steering, a PI speed controller with feed-forward.

A plan is the policy's 20 waypoints p_1 … p_20 at 0.25 s intervals, expressed in the world when it is made, with
p_0 the ego's position at that time. The controller tracks it at the simulation rate (20 Hz) until the next plan
replaces it 0.5 s later (the first 0.5 s of every 5 s plan is executed, as in receding-horizon control).

Steering, pure pursuit (Coulter 1992): the goal point g lies on the plan polyline at arc length s* + L_d past the
ego's projection s*, with look-ahead L_d = clip(L_0 + k_v · v, L_min, L_max) (the polyline continues straight past
p_20). With α the bearing of g from the direction of travel (heading + the slip β of the last command), the circle
through the ego and g has curvature

    κ = 2 sin α / L_d.

highway-env's kinematic bicycle turns at ψ̇ = v sin β / (ℓ/2) with slip angle β = atan(½ tan δ) (ℓ the vehicle's
length), so the steering angle realising κ is exactly

    β = asin(clip(κ ℓ / 2, −1, 1)),    δ = atan(2 tan β),    clipped to ±δ_max.

A plan shorter than 0.5 m (a stop) holds δ = 0.

Speed: the plan's speed on waypoint segment k is v_k = |p_{k+1} − p_k| / 0.25 s, read at the segment midpoints
and interpolated linearly; at time t since the plan, with a lead t_lead that offsets the integration delay,

    v_ref = v(t + t_lead),    a = dv/dt(t + t_lead) + k_p (v_ref − v) + k_i ∫ (v_ref − v) dt,

clipped to [a_min, a_max] and to a ≥ −v / Δt, so the ego brakes to a standstill but never reverses. The integral
only accumulates while the output is not saturated (conditional integration), is clamped, and is kept across
plans; :meth:`TrackingController.reset` clears it for a new episode.
"""

from __future__ import annotations

import numpy as np

WAYPOINT_DT = 0.25  # s between plan waypoints (4 Hz)
_RESAMPLE_M = 0.25  # the polyline is resampled at this spacing for the projection


class TrackingController:
    """Pure pursuit + PI speed control of one vehicle along a world-frame plan (equations in the module doc)."""

    def __init__(
        self,
        *,
        dt: float = 0.05,
        lookahead_base_m: float = 2.0,
        lookahead_gain_s: float = 0.8,
        lookahead_min_m: float = 3.0,
        lookahead_max_m: float = 25.0,
        speed_kp: float = 1.5,
        speed_ki: float = 0.2,
        speed_lead_s: float = 0.25,
        accel_min: float = -8.0,
        accel_max: float = 4.0,
        max_steering_rad: float = np.pi / 3,
        integral_limit: float = 5.0,
    ):
        if dt <= 0 or lookahead_min_m <= 0 or lookahead_max_m < lookahead_min_m or accel_min >= 0 or accel_max <= 0:
            raise ValueError("dt, look-ahead bounds and acceleration limits must be positive and ordered")
        self.dt = dt
        self.lookahead = (lookahead_base_m, lookahead_gain_s, lookahead_min_m, lookahead_max_m)
        self.speed_kp, self.speed_ki, self.speed_lead_s = speed_kp, speed_ki, speed_lead_s
        self.accel_min, self.accel_max = accel_min, accel_max
        self.max_steering_rad = max_steering_rad
        self.integral_limit = integral_limit
        self._integral = 0.0
        self._beta = 0.0  # slip angle of the last command: the velocity points along heading + β
        self._path: np.ndarray | None = None
        self._path_s: np.ndarray | None = None
        self._speeds: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the plan and the speed integral (a new episode)."""
        self._integral = self._beta = 0.0
        self._path = self._path_s = self._speeds = None

    def set_plan(self, waypoints_world: np.ndarray, origin_world: np.ndarray) -> None:
        """Track ``waypoints_world`` [20, 2] (world frame, 0.25 … 5 s) planned from ``origin_world`` [2]."""
        pts = np.concatenate([np.asarray(origin_world, float)[None], np.asarray(waypoints_world, float)])
        if pts.shape != (21, 2) or not np.isfinite(pts).all():
            raise ValueError(f"a plan is 20 finite (x, y) waypoints, got shape {tuple(waypoints_world.shape)}")
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self._speeds = seg / WAYPOINT_DT
        keep = np.concatenate([[True], seg > 1e-6])
        poly = pts[keep]
        if len(poly) >= 2 and seg.sum() >= 0.5:
            end_dir = poly[-1] - poly[-2]
            end_dir = end_dir / np.linalg.norm(end_dir)
            poly = np.concatenate([poly, poly[-1:] + self.lookahead[3] * end_dir[None]])  # continue straight
            cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
            s = np.arange(0.0, cum[-1] + 1e-9, _RESAMPLE_M)
            self._path = np.stack([np.interp(s, cum, poly[:, 0]), np.interp(s, cum, poly[:, 1])], axis=1)
            self._path_s = s
        else:
            self._path = self._path_s = None  # a stop: no path to follow

    def reference_speed(self, t: float) -> tuple[float, float]:
        """(v_ref, dv/dt) of the current plan at ``t`` seconds after it was made (lead included)."""
        if self._speeds is None:
            raise RuntimeError("no plan: call set_plan first")
        mids = (np.arange(len(self._speeds)) + 0.5) * WAYPOINT_DT
        tq = t + self.speed_lead_s
        v = float(np.interp(tq, mids, self._speeds))
        k = int(np.clip(np.searchsorted(mids, tq) - 1, 0, len(mids) - 2))
        dv = 0.0 if not mids[0] <= tq <= mids[-1] else float((self._speeds[k + 1] - self._speeds[k]) / WAYPOINT_DT)
        return v, dv

    def steering(self, position: np.ndarray, heading: float, speed: float, length: float) -> float:
        """Pure-pursuit steering angle (rad, + turns left in the world frame) towards the current plan."""
        if self._path is None:
            self._beta = 0.0
            return 0.0
        base, gain, lo, hi = self.lookahead
        ld = float(np.clip(base + gain * max(speed, 0.0), lo, hi))
        k = int(np.argmin(np.sum((self._path - position) ** 2, axis=1)))
        g = int(np.searchsorted(self._path_s, self._path_s[k] + ld))
        goal = self._path[min(g, len(self._path) - 1)]
        d = goal - position
        alpha = np.arctan2(d[1], d[0]) - (heading + self._beta)  # bearing from the direction of travel
        dist = max(float(np.hypot(*d)), 1e-3)
        kappa = 2.0 * np.sin(alpha) / dist
        beta = np.arcsin(np.clip(kappa * length / 2.0, -1.0, 1.0))
        delta = float(np.clip(np.arctan(2.0 * np.tan(beta)), -self.max_steering_rad, self.max_steering_rad))
        self._beta = float(np.arctan(0.5 * np.tan(delta)))
        return delta

    def action(self, t: float, position: np.ndarray, heading: float, speed: float, length: float) -> dict[str, float]:
        """``{"steering", "acceleration"}`` (world frame: + steering turns left) at ``t`` s after the plan."""
        v_ref, dv = self.reference_speed(t)
        err = v_ref - speed
        integral = float(np.clip(self._integral + err * self.dt, -self.integral_limit, self.integral_limit))
        a = dv + self.speed_kp * err + self.speed_ki * integral
        if self.accel_min <= a <= self.accel_max:  # conditional integration: no wind-up while saturated
            self._integral = integral
        a = float(np.clip(a, self.accel_min, self.accel_max))
        a = max(a, -max(speed, 0.0) / self.dt)  # brake to a standstill, never reverse
        return {"steering": self.steering(np.asarray(position, float), heading, speed, length), "acceleration": a}
