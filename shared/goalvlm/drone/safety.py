"""The safety envelope the gateway enforces whatever the agents send (pure logic, time passed in).

* :class:`Geofence` -- a box in the map frame (default the paper's lab: 10 x 5 m centred on the map origin,
  altitude 0 .. 2 m).
* :class:`SafetyEnvelope` -- fence + maximum step per command + maximum speed / yaw rate. ``check`` refuses a
  target (it is never sent); ``ramp`` moves the setpoint that *is* sent toward the target no faster than the
  speed limits, so even a permitted step cannot be flown faster than allowed.
* :class:`Watchdog` -- "no command for T s" (hold) and "no heartbeat for T s" (link lost) share it.
* :class:`ArmingInterlock` -- no arming unless the operator enabled it (config or an explicit command).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from goalvlm.drone.frames import MapPose
from goalvlm.geometry import wrap_angle


@dataclass(frozen=True)
class Verdict:
    ok: bool
    reason: str = ""


@dataclass(frozen=True)
class Geofence:
    x_min: float = -5.0
    x_max: float = 5.0
    y_min: float = -2.5
    y_max: float = 2.5
    z_min: float = 0.0
    z_max: float = 2.0

    def __post_init__(self) -> None:
        if not (self.x_min < self.x_max and self.y_min < self.y_max and self.z_min < self.z_max):
            raise ValueError(f"empty geofence {self}")

    def contains(self, x: float, y: float, z: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max and self.z_min <= z <= self.z_max

    def why_outside(self, x: float, y: float, z: float) -> str:
        out = []
        if not self.x_min <= x <= self.x_max:
            out.append(f"x {x:.2f} not in [{self.x_min}, {self.x_max}]")
        if not self.y_min <= y <= self.y_max:
            out.append(f"y {y:.2f} not in [{self.y_min}, {self.y_max}]")
        if not self.z_min <= z <= self.z_max:
            out.append(f"altitude {z:.2f} not in [{self.z_min}, {self.z_max}]")
        return "; ".join(out)


@dataclass(frozen=True)
class SafetyEnvelope:
    fence: Geofence = Geofence()
    max_step_m: float = 0.5  # farthest a single command may move the vehicle (FORWARD is 0.25 m)
    max_climb_m: float = 2.0  # vertical part of one step (takeoff and landing are autopilot commands)
    max_speed_mps: float = 0.5
    max_yaw_rate_rad_s: float = math.radians(45.0)

    def check(self, current: MapPose, target: MapPose) -> Verdict:
        values = (target.x, target.y, target.z, target.theta)
        if not all(math.isfinite(v) for v in values):
            return Verdict(False, f"target not finite: {values}")
        if not self.fence.contains(target.x, target.y, target.z):
            return Verdict(False, f"outside the geofence: {self.fence.why_outside(target.x, target.y, target.z)}")
        step = math.hypot(target.x - current.x, target.y - current.y)
        if step > self.max_step_m + 1e-9:
            return Verdict(False, f"step {step:.2f} m exceeds the maximum {self.max_step_m} m")
        if abs(target.z - current.z) > self.max_climb_m + 1e-9:
            return Verdict(False, f"climb {target.z - current.z:.2f} m exceeds the maximum {self.max_climb_m} m")
        return Verdict(True)

    def ramp(self, start: MapPose, target: MapPose, elapsed_s: float) -> MapPose:
        """The setpoint to send ``elapsed_s`` after a move from ``start`` to ``target`` began."""
        elapsed_s = max(0.0, elapsed_s)
        dx, dy, dz = target.x - start.x, target.y - start.y, target.z - start.z
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        frac = 1.0 if dist < 1e-9 else min(1.0, self.max_speed_mps * elapsed_s / dist)
        dth = float(wrap_angle(target.theta - start.theta))
        max_turn = self.max_yaw_rate_rad_s * elapsed_s
        turned = dth if abs(dth) <= max_turn else math.copysign(max_turn, dth)
        return MapPose(start.x + frac * dx, start.y + frac * dy, start.z + frac * dz,
                       float(wrap_angle(start.theta + turned)))


class Watchdog:
    """Expires ``timeout_s`` after the last ``feed``; ``fired`` tells the first expiry once per silence."""

    def __init__(self, timeout_s: float, now: float | None = None):
        if timeout_s <= 0:
            raise ValueError("watchdog timeout must be positive")
        self.timeout_s = timeout_s
        self.last_feed: float | None = now
        self._latched = False

    def feed(self, now: float) -> None:
        self.last_feed = now
        self._latched = False

    def age(self, now: float) -> float | None:
        return None if self.last_feed is None else now - self.last_feed

    def expired(self, now: float) -> bool:
        age = self.age(now)
        return age is not None and age > self.timeout_s

    def fired(self, now: float) -> bool:
        """True exactly once when the watchdog expires (until fed again)."""
        if self.expired(now) and not self._latched:
            self._latched = True
            return True
        return False


class ArmingInterlock:
    """Arming is allowed only while the operator has enabled it."""

    def __init__(self, enabled: bool = False):
        self.enabled = enabled

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False

    def check_arm(self) -> Verdict:
        if not self.enabled:
            return Verdict(False, "arming interlock: not enabled (set gateway.arming_enabled or send enable_arming)")
        return Verdict(True)
