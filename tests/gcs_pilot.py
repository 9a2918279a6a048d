"""A scripted pilot on the SITL's ground-station port (pymavlink, system 255): arm, take off, select modes;
and :func:`read_tlog`, the companion's telemetry log as records.

Blocking calls with timeouts, for end-to-end tests that run the companion as a separate process.
"""

from __future__ import annotations

import time

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

OURS = (1, 191)  # the companion's mavlink.system_id, component_id
PX4_MAIN = {"POSCTL": 3, "OFFBOARD": 6, "AUTO": 4}
PX4_AUTO_SUB = {"LOITER": 3, "LAND": 6}


def read_tlog(path) -> list[tuple[float, str, object]]:
    """(wall s, 'out' | 'in', message) of every record of a .tlog (signed frames parse without the key)."""
    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            return out
        if m.get_type() == "BAD_DATA":
            continue
        src = (m.get_srcSystem(), m.get_srcComponent())
        out.append((m._timestamp, "out" if src == OURS else "in", m))


class Pilot:
    def __init__(self, gcs_port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port}", source_system=255, source_component=190,
                                               dialect="common")  # fmt: skip
        self.mode = ""
        self.armed = False
        self.landed_state = 0
        self.z_up_m = 0.0

    def pump(self, seconds: float = 0.0) -> None:
        """Read everything that arrives for ``seconds`` (at least once)."""
        deadline = time.monotonic() + seconds
        while True:
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None:
                self._on(msg)
            if time.monotonic() >= deadline:
                return

    def _on(self, msg) -> None:
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.autopilot != mav.MAV_AUTOPILOT_INVALID:
            self.armed = bool(msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            main, sub = (msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF
            name = {v: k for k, v in PX4_MAIN.items()}.get(main, f"MAIN{main}")
            if name == "AUTO":
                name += "." + {v: k for k, v in PX4_AUTO_SUB.items()}.get(sub, {2: "TAKEOFF"}.get(sub, f"SUB{sub}"))
            self.mode = name
        elif t == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif t == "LOCAL_POSITION_NED":
            self.z_up_m = -msg.z

    def wait(self, cond, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > deadline:
                raise TimeoutError(f"pilot: no {what} within {timeout_s} s (mode {self.mode}, armed {self.armed})")
            self.pump(0.05)

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(1, 1, command, 0, *p)
        self.pump(0.1)

    def set_mode(self, main: str, sub: str | None = None) -> None:
        self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN[main],
                     PX4_AUTO_SUB[sub] if sub else 0)  # fmt: skip
        want = main if sub is None else f"{main}.{sub}"
        self.wait(lambda: self.mode == want, 5.0, f"mode {want}")

    def arm_and_take_off(self, altitude_m: float) -> None:
        self.wait(lambda: self.mode != "", 20.0, "autopilot heartbeat")
        self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.wait(lambda: self.armed, 5.0, "armed")
        self.conn.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", altitude_m, mav.MAV_PARAM_TYPE_REAL32)
        self.pump(0.2)
        self.command(mav.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 7))  # to MIS_TAKEOFF_ALT
        self.wait(lambda: self.landed_state == mav.MAV_LANDED_STATE_IN_AIR and self.z_up_m > altitude_m - 0.2
                  and self.mode == "AUTO.LOITER", 30.0, f"takeoff to {altitude_m} m")  # fmt: skip

    def land(self) -> None:
        self.command(mav.MAV_CMD_NAV_LAND)
        self.wait(lambda: not self.armed, 60.0, "landed and disarmed")

    def close(self) -> None:
        self.conn.close()
