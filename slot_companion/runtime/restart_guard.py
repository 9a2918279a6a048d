"""Restart safety: remember which autopilot boot the companion has armed, so that no later process arms it again.

PX4 does not report "has flown since boot". So the companion writes a marker (JSON, fsync'ed) into
``runtime.state_dir`` just before it arms a vehicle in ``auto`` mode: the autopilot's system id and its boot
time on the wall clock (now - time_boot_ms). A process starting in ``auto`` that finds a marker for the
same system and the same boot (within ``BOOT_MATCH_S``) refuses to arm: the vehicle has flown since the
autopilot booted, and whatever ended that flight (a pilot, a failsafe, a crash of the companion) must be
looked at by a person first. A reboot of the autopilot clears it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

BOOT_MATCH_S = 2.0  # s, two boot-time estimates closer than this are the same boot
MARKER = "armed-boots.json"


def boot_wall_time_s(wall_now_s: float, time_boot_ms: int) -> float:
    """The autopilot's boot instant on the wall clock (s since the epoch)."""
    return wall_now_s - time_boot_ms * 1e-3


def flown_since_boot(state_dir: str | Path, system_id: int, boot_wall_s: float) -> bool:
    """True when this process, or an earlier one, armed system ``system_id`` during its current boot."""
    try:
        data = json.loads((Path(state_dir) / MARKER).read_text())
        entry = data.get(str(system_id))
        return entry is not None and abs(float(entry["boot_wall_s"]) - boot_wall_s) < BOOT_MATCH_S
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False  # no marker (or an unreadable one: the other checks, armed and in the air, still hold)


def mark_armed(state_dir: str | Path, system_id: int, boot_wall_s: float) -> None:
    """Record that system ``system_id`` is being armed in its boot at ``boot_wall_s`` (written atomically)."""
    d = Path(state_dir)
    d.mkdir(parents=True, exist_ok=True)
    path = d / MARKER
    try:
        data = json.loads(path.read_text())
        if not isinstance(data, dict):
            data = {}
    except (OSError, ValueError):
        data = {}
    data[str(system_id)] = {"boot_wall_s": boot_wall_s}
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(data, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
