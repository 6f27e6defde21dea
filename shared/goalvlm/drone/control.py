"""From a discrete action to a pose target, and the tracker that flies a target until reached or timed out.

Pure logic: the gateway feeds poses and times, the tracker answers what setpoint to send and when the
command is over. Targets are relative to the pose when the command starts (FORWARD: 0.25 m along the
heading; turns: 30 / 10 deg about the vertical), at the current altitude.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

from goalvlm.actions import Action
from goalvlm.drone.frames import MapPose
from goalvlm.drone.safety import SafetyEnvelope
from goalvlm.geometry import wrap_angle


def action_target(action: Action, current: MapPose, forward_m: float = 0.25, turn_rad: float = math.radians(30.0),
                  small_turn_rad: float = math.radians(10.0)) -> MapPose:
    """Where ``action`` should take a vehicle at ``current`` (STOP: stay)."""
    if action == Action.FORWARD:
        return MapPose(current.x + forward_m * math.cos(current.theta), current.y + forward_m * math.sin(current.theta),
                       current.z, current.theta)
    if action.is_turn:
        angle = turn_rad if action in (Action.TURN_LEFT, Action.TURN_RIGHT) else small_turn_rad
        return MapPose(current.x, current.y, current.z, float(wrap_angle(current.theta + action.turn_sign() * angle)))
    if action == Action.STOP:
        return current
    raise ValueError(f"unknown action {action!r}")


Outcome = Literal["reached", "timed_out"]


@dataclass
class TrackerStep:
    setpoint: MapPose | None  # what to send now (None: nothing, e.g. the autopilot flies a takeoff itself)
    outcome: Outcome | None  # set once the command is over


class SetpointTracker:
    """Flies one target: ramps the sent setpoint at the envelope's speed limits, reports ``reached`` once the
    pose is within tolerance for ``settle_s``, or ``timed_out`` after ``timeout_s``."""

    def __init__(self, start: MapPose, target: MapPose, started_at: float, envelope: SafetyEnvelope,
                 timeout_s: float = 8.0, position_tolerance_m: float = 0.08,
                 yaw_tolerance_rad: float = math.radians(4.0), settle_s: float = 0.2, send_setpoints: bool = True):
        self.start, self.target, self.started_at = start, target, started_at
        self.envelope, self.timeout_s = envelope, timeout_s
        self.position_tolerance_m, self.yaw_tolerance_rad, self.settle_s = (
            position_tolerance_m, yaw_tolerance_rad, settle_s)
        self.send_setpoints = send_setpoints
        self._within_since: float | None = None

    def error(self, pose: MapPose) -> tuple[float, float]:
        """(position error in metres, absolute heading error in radians)."""
        pos = math.sqrt((pose.x - self.target.x) ** 2 + (pose.y - self.target.y) ** 2 + (pose.z - self.target.z) ** 2)
        return pos, abs(float(wrap_angle(pose.theta - self.target.theta)))

    def step(self, now: float, pose: MapPose) -> TrackerStep:
        setpoint = self.envelope.ramp(self.start, self.target, now - self.started_at) if self.send_setpoints else None
        pos_err, yaw_err = self.error(pose)
        if pos_err <= self.position_tolerance_m and yaw_err <= self.yaw_tolerance_rad:
            self._within_since = now if self._within_since is None else self._within_since
            if now - self._within_since >= self.settle_s:
                return TrackerStep(setpoint, "reached")
        else:
            self._within_since = None
        if now - self.started_at > self.timeout_s:
            return TrackerStep(setpoint, "timed_out")
        return TrackerStep(setpoint, None)


class PoseHistory:
    """Recent ``(time, pose)`` samples; ``at(t)`` interpolates the pose at a frame's capture time."""

    def __init__(self, horizon_s: float = 2.0, max_samples: int = 512):
        self.horizon_s = horizon_s
        self._t: deque[float] = deque(maxlen=max_samples)
        self._p: deque[MapPose] = deque(maxlen=max_samples)

    def add(self, t: float, pose: MapPose) -> None:
        if self._t and t <= self._t[-1]:
            return  # out of order or duplicate: keep the series monotonic
        self._t.append(t)
        self._p.append(pose)
        while self._t and self._t[-1] - self._t[0] > self.horizon_s:
            self._t.popleft()
            self._p.popleft()

    def latest(self) -> tuple[float, MapPose] | None:
        return (self._t[-1], self._p[-1]) if self._t else None

    def at(self, t: float, max_extrapolation_s: float = 0.25) -> MapPose | None:
        """Linear interpolation (heading along the short arc); the nearest end within
        ``max_extrapolation_s`` outside the samples; ``None`` when no sample is close enough."""
        if not self._t:
            return None
        times = list(self._t)
        i = bisect.bisect_left(times, t)
        if i == 0:
            return self._p[0] if times[0] - t <= max_extrapolation_s else None
        if i == len(times):
            return self._p[-1] if t - times[-1] <= max_extrapolation_s else None
        t0, t1 = times[i - 1], times[i]
        a, b = self._p[i - 1], self._p[i]
        w = (t - t0) / (t1 - t0)
        dth = float(wrap_angle(b.theta - a.theta))
        return MapPose(a.x + w * (b.x - a.x), a.y + w * (b.y - a.y), a.z + w * (b.z - a.z),
                       float(wrap_angle(a.theta + w * dth)))
