"""Service wiring: a daemon with its link, camera, flight log, systemd notifier and signals; ``run``.

Exit codes of ``slot-companion run`` (the systemd unit restarts only on :data:`EXIT_ERROR` and on a
crash; ``RestartPreventExitStatus`` lists the others):

| code | status | what happened |
|---|---|---|
| 0 | completed / stopped | the mission ended, or SIGTERM / SIGINT stopped the session |
| 1 | error | the companion failed (no autopilot, a link error, an internal error) |
| 2 | - | bad input (configuration, arguments, URLs, key file) before anything flew |
| 3 | preempted | ``auto``: the pilot or a ground station took the vehicle |
| 4 | failsafe | ``auto``: a failsafe ended the mission |
| 5 | refused | ``auto``: the vehicle was armed, in the air, had flown since boot, or its limits were lax |
"""

from __future__ import annotations

import asyncio
import dataclasses
import gc
import logging
import signal
import sys

import numpy as np

from ..mavlink.link import LinkError, MavlinkLink
from .daemon import CompanionDaemon, SystemdNotifier
from .flight_log import FlightLog
from .mission import Mission, MissionResult

log = logging.getLogger(__name__)

GIL_SWITCH_S = 0.001  # s, Python's thread switch interval while serving (default 0.005)
EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_PREEMPTED, EXIT_FAILSAFE, EXIT_REFUSED = 0, 1, 2, 3, 4, 5
EXIT_CODES = {"completed": EXIT_OK, "stopped": EXIT_OK, "error": EXIT_ERROR, "preempted": EXIT_PREEMPTED,
              "failsafe": EXIT_FAILSAFE, "refused": EXIT_REFUSED}  # fmt: skip


def frame_clock_for(camera_url: str) -> str:
    """SITL camera frames carry the simulator's (= the autopilot's) clock; other sources use ours."""
    return "autopilot" if camera_url.startswith("sitl") else "local"


async def serve(
    config,
    *,
    url: str | None = None,
    camera_url: str | None = None,
    mission: Mission | None = None,
    log_dir: str | None = None,
    seed: int = 0,
    install_signal_handlers: bool = True,
    pipeline=None,
    start_mode: str | None = None,
    on_status=None,
) -> tuple[MissionResult, str | None]:
    """Connect (``mavlink.url`` unless ``url``), open the camera (``None`` / ``"none"`` = no camera), run one
    session in ``start_mode`` (``runtime.start_mode`` unless given) with the real pipeline (or ``pipeline``);
    ``on_status(line)`` gets the daemon's live status line twice a second.
    Returns (result, flight-log path); the MAVLink telemetry log (``mavlink.tlog``) is the same path with
    ``.tlog``. Raises ``LinkError`` / ``ValueError`` for bad URLs and key files before anything flies."""
    from ..perception.frames import Intrinsics
    from ..perception.sources import open_frame_source

    link = MavlinkLink.from_config(config.mavlink, url)  # bad URLs and keys fail here, before any work
    if camera_url == "none":
        camera_url = None
    if camera_url:  # a bad camera URL fails here, before anything flies; the perception process opens its own
        open_frame_source(camera_url, Intrinsics.from_config(config.camera),
                          timeout_s=config.perception.frame_timeout_s).close()  # fmt: skip
    if pipeline is None:
        from .pipeline import Pipeline

        pipeline = Pipeline(config, np.random.default_rng(seed))
    mode = start_mode or config.runtime.start_mode
    flight_log = FlightLog(log_dir or config.runtime.log_dir, config,
                           {"mavlink_url": link.url, "camera_url": camera_url, "start_mode": mode,
                            "mission": dataclasses.asdict(mission or Mission())})  # fmt: skip
    if config.mavlink.tlog:  # every MAVLink message in and out, beside the flight log
        link.open_tlog(flight_log.path.with_suffix(".tlog"))
    notifier = SystemdNotifier()
    loop = asyncio.get_running_loop()
    switch_s = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_S)  # the event loop gets the GIL back from the solver thread sooner
    gc.collect()
    gc.freeze()  # what was built so far is never traversed again: a full collection in flight 38-45 ms -> 0.5-1.7
    try:
        await link.start()
        daemon = CompanionDaemon(
            config, pipeline, link, camera_url=camera_url, frame_clock=frame_clock_for(camera_url or ""),
            flight_log=flight_log, mission=mission, notifier=notifier, start_mode=mode, on_status=on_status,
        )  # fmt: skip
        if install_signal_handlers:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, daemon.request_stop, f"signal {signal.Signals(sig).name}")
        result = await daemon.run()
    finally:
        if install_signal_handlers:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        sys.setswitchinterval(switch_s)
        gc.unfreeze()
        notifier.notify("STOPPING=1")
        notifier.close()
        await link.close()
        flight_log.close()
    return result, str(flight_log.path)


def run_command(config, args) -> int:
    """``slot-companion run``: exit codes in the module docstring."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not args.duration >= 0:
        print("error: --duration must be >= 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    mode = args.start_mode or config.runtime.start_mode
    mission = Mission(duration_s=args.duration or None)
    try:
        result, log_path = asyncio.run(serve(config, url=args.url, camera_url=args.camera, mission=mission,
                                             log_dir=args.log_dir, seed=args.seed, start_mode=mode))  # fmt: skip
    except (LinkError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(f"{mode} session {result.status}{': ' + result.reason if result.reason else ''} (flight log {log_path})")
    return EXIT_CODES.get(result.status, EXIT_ERROR)
