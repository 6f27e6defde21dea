"""Drone side of the ground station (pure logic unless a module says otherwise).

* ``frames``  -- NED (autopilot) <-> project map frame; the ONLY place that knows NED.
* ``control`` -- discrete action -> pose target, the setpoint tracker, pose history for capture-time stamps.
* ``safety``  -- geofence / step / speed envelope, command watchdog, link monitor, arming interlock.
* ``mavlink_link`` -- the pymavlink wrapper (I/O: a serial or UDP link to the autopilot).
* ``sources`` -- RGB-D sources: RealSense (``pyrealsense2``, optional) and recordings (TUM layout, our npz).

The gateway service (``services/gateway``) wires them to the bus.
"""
