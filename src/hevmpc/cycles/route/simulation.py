"""One drive: SUMO runs headless under TraCI until the ego vehicle has crossed the route.

SUMO runs as a child process that this module owns: it is killed in a ``finally`` whatever
happens (an error, a timeout, Ctrl-C), and it also quits by itself when the TraCI socket closes,
so it never outlives the command. Each TraCI call has a socket timeout and the whole drive a wall
clock limit, so a hung SUMO is an error, not a hang. A drive in which the ego vehicle is stuck,
teleported, in a collision or leaves the route early is returned as failed, with the reason, for
the caller to redraw.
"""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hevmpc.cycles.cycle import MAX_ACCEL_MPS2
from hevmpc.cycles.route.model import Route
from hevmpc.cycles.route.network import EGO_ID, Network, demand_xml, signal_programs_xml
from hevmpc.cycles.route.sumo_tools import SumoError, SumoTools, import_traci
from hevmpc.cycles.route.variation import DriveSettings

STEP_LENGTH_S = 1.0
"""SUMO's step, also the sample time of the speed trace (SUMO's default step)."""
CONNECT_TIMEOUT_S = 60.0
"""SUMO loads the network before it listens; a 50 km route loads in well under a second."""
CALL_TIMEOUT_S = 30.0
"""One TraCI call (one simulation step at most) taking longer than this means SUMO hangs."""
SUMO_EXIT_TIMEOUT_S = 5.0
"""After TraCI's close SUMO writes its outputs and quits; it is killed if it has not by then."""
STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})
"""The signals that unwind a drive (an interrupt, a pool worker's end): held while SUMO starts."""
DRIVE_WALL_TIMEOUT_S = 300.0
"""Wall-clock limit of one drive; a 9.6 km drive takes about a second."""
EGO_STUCK_S = 300.0
"""The ego vehicle standing this long without a break is stuck (longer than any red, 240 s)."""
MIN_MEAN_SPEED_KPH = 5.0
"""A drive slower than this on average (walking pace) is given up as stuck in a jam."""
TIME_TO_TELEPORT_S = 600.0
"""SUMO's jam resolution: a vehicle blocked this long is teleported (the ego is stuck first)."""
STANDSTILL_MPS = 0.1
"""Below this the vehicle stands (as in ``Cycle.stops``)."""
STOP_AT_SIGNAL_M = 200.0
"""A standstill within this distance before a signal counts as a stop at that signal (a queue)."""
END_ZONE_M = 20.0
"""Standstills this close to the end are the arrival, not stops on the way."""
MIN_LENGTH_FRACTION = 0.98
"""A drive shorter than this fraction of the route did not reach its end."""
SUMO_OPTIONS = (
    "--no-step-log",
    "true",
    "--no-warnings",
    "true",
    "--duration-log.disable",
    "true",
    "--xml-validation",
    "never",
    "--collision.action",
    "warn",
)


@dataclass
class DriveRun:
    """What one SUMO run gave: the ego's 1 Hz trace or the reason the drive failed."""

    speed_mps: np.ndarray
    distance_m: np.ndarray
    """Odometer at each sample."""
    depart_s: float = 0.0
    """Simulated time of the ego's departure (later than planned if the first edge was full)."""
    stops: list[dict[str, Any]] = field(default_factory=list)
    """Each standstill on the way (the arrival excluded): time and position in the drive, and
    the signal ahead if it is within ``STOP_AT_SIGNAL_M`` (its id, distance and colour)."""
    background_teleports: int = 0
    failure: str | None = None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return int(s.getsockname()[1])


def _connect(traci, port: int, proc: subprocess.Popen, log: Path):
    deadline = time.monotonic() + CONNECT_TIMEOUT_S
    while True:
        if proc.poll() is not None:
            raise SumoError(f"SUMO exited with code {proc.returncode} before TraCI connected: {_tail(log)}")
        try:
            # numRetries=0: a single attempt, so traci prints nothing; the loop here retries.
            return traci.connect(port, numRetries=0, proc=proc)
        except (traci.exceptions.FatalTraCIError, traci.exceptions.TraCIException, OSError):
            if time.monotonic() > deadline:
                raise SumoError(f"no TraCI connection to SUMO within {CONNECT_TIMEOUT_S:g} s") from None
            time.sleep(0.02)


def _tail(log: Path, lines: int = 5) -> str:
    try:
        text = log.read_text(errors="replace").strip().splitlines()
    except OSError:
        return "(no SUMO log)"
    return " | ".join(text[-lines:]) or "(SUMO printed nothing)"


def run_drive(
    route: Route, network: Network, settings: DriveSettings, tools: SumoTools, folder: Path, tag: str
) -> DriveRun:
    """Simulate one drive with SUMO; its input files and log go into ``folder`` (a temp dir)."""
    traci = import_traci(tools)
    tc = traci.constants
    max_drive_s = route.length_m / (MIN_MEAN_SPEED_KPH / 3.6)
    end_s = settings.ego_depart_s + max_drive_s + 1.0
    demand = folder / f"{tag}.rou.xml"
    programs = folder / f"{tag}.tls.xml"
    log = folder / f"{tag}.log"
    demand.write_text(demand_xml(route, network, settings, end_s))
    offsets = list(settings.signal_offsets_s)
    programs.write_text(signal_programs_xml(route, network, offsets))
    port = _free_port()
    cmd = [
        str(tools.sumo),
        "--net-file",
        str(network.net_file),
        "--route-files",
        str(demand),
        "--additional-files",
        str(programs),
        "--step-length",
        f"{STEP_LENGTH_S:g}",
        "--seed",
        str(settings.sumo_seed),
        "--begin",
        "0",
        "--end",
        f"{end_s:.0f}",
        "--time-to-teleport",
        f"{TIME_TO_TELEPORT_S:g}",
        *SUMO_OPTIONS,
        "--remote-port",
        str(port),
    ]
    wall_deadline = time.monotonic() + DRIVE_WALL_TIMEOUT_S
    conn = None
    with log.open("w") as log_file:
        # a signal that unwinds the drive (a pool worker's SIGTERM, ``drives._on_sigterm``) while
        # Popen waits for SUMO's exec would leave that SUMO behind, unknown to the ``finally``
        # below: held back until ``proc`` exists (SUMO itself starts with the mask as it was)
        held = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            proc = subprocess.Popen(
                cmd,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=folder,
                preexec_fn=lambda: signal.pthread_sigmask(signal.SIG_SETMASK, held),
            )
        except OSError as exc:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)
            raise SumoError(f"cannot start SUMO ({tools.sumo}): {exc}") from None
        try:
            signal.pthread_sigmask(signal.SIG_SETMASK, held)  # a held signal is handled here
            conn = _connect(traci, port, proc, log)
            sock = getattr(conn, "_socket", None)
            if sock is not None:  # traci has no public call timeout; a hung SUMO must not hang us
                sock.settimeout(CALL_TIMEOUT_S)
            return _drive_loop(conn, tc, route, settings, end_s, wall_deadline)
        except (traci.exceptions.FatalTraCIError, traci.exceptions.TraCIException) as exc:
            raise SumoError(
                f"SUMO failed during drive {tag} (it quit or gave no answer within {CALL_TIMEOUT_S:g} s): "
                f"{exc}; SUMO log: {_tail(log)}"
            ) from None
        finally:
            closed = False
            if conn is not None:
                # if this raises, SUMO is already gone or failing; the kill below ends it anyway
                with contextlib.suppress(Exception):
                    conn.close(wait=False)
                    closed = True
            if closed:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=SUMO_EXIT_TIMEOUT_S)
            if proc.poll() is None:
                proc.kill()
            proc.wait()


def _drive_loop(
    conn, tc, route: Route, settings: DriveSettings, end_s: float, wall_deadline: float
) -> DriveRun:
    conn.simulation.subscribe(
        [
            tc.VAR_TIME,
            tc.VAR_DEPARTED_VEHICLES_IDS,
            tc.VAR_ARRIVED_VEHICLES_IDS,
            tc.VAR_TELEPORT_STARTING_VEHICLES_IDS,
            tc.VAR_COLLIDING_VEHICLES_IDS,
        ]
    )
    speeds: list[float] = []
    odometer: list[float] = []
    stops: list[dict[str, Any]] = []
    background_teleports = 0
    depart_s: float | None = None
    standing_s = 0.0
    moved = False

    def failed(reason: str) -> DriveRun:
        return DriveRun(
            np.array(speeds), np.array(odometer), depart_s or 0.0, stops, background_teleports, reason
        )

    while True:
        if time.monotonic() > wall_deadline:
            raise SumoError(f"a drive took longer than {DRIVE_WALL_TIMEOUT_S:g} s of wall time")
        conn.simulationStep()
        sim = conn.simulation.getSubscriptionResults()
        t = float(sim[tc.VAR_TIME])
        teleported = sim[tc.VAR_TELEPORT_STARTING_VEHICLES_IDS]
        background_teleports += sum(1 for v in teleported if v != EGO_ID)
        if depart_s is None:
            if EGO_ID in sim[tc.VAR_DEPARTED_VEHICLES_IDS]:
                depart_s = t
                conn.vehicle.subscribe(EGO_ID, [tc.VAR_SPEED, tc.VAR_DISTANCE, tc.VAR_STOPSTATE])
            elif t >= end_s - 1.0:
                return failed(f"the ego vehicle could not enter the route by t={t:.0f} s (first edge full)")
            else:
                continue
        if EGO_ID in teleported:
            return failed(f"the ego vehicle was teleported at {t - depart_s:.0f} s into the drive")
        if EGO_ID in sim[tc.VAR_COLLIDING_VEHICLES_IDS]:
            return failed(f"the ego vehicle collided at {t - depart_s:.0f} s into the drive")
        if EGO_ID in sim[tc.VAR_ARRIVED_VEHICLES_IDS]:
            return failed(f"the ego vehicle left the network at {t - depart_s:.0f} s before its end stop")
        ego = conn.vehicle.getSubscriptionResults(EGO_ID)
        speed = max(float(ego[tc.VAR_SPEED]), 0.0)
        stopped_at_end = bool(int(ego[tc.VAR_STOPSTATE]) & 1)
        speeds.append(0.0 if stopped_at_end else speed)
        odometer.append(max(float(ego[tc.VAR_DISTANCE]), 0.0))
        if stopped_at_end:
            break
        if speed < STANDSTILL_MPS:
            if moved and standing_s == 0.0:
                stops.append(_stop_record(conn, t - depart_s, odometer[-1]))
            standing_s += STEP_LENGTH_S
            if standing_s >= EGO_STUCK_S:
                return failed(
                    f"the ego vehicle stood still for {standing_s:.0f} s at {odometer[-1]:.0f} m (stuck)"
                )
        else:
            moved = True
            standing_s = 0.0
        if t >= end_s - 1.0:
            return failed(
                f"the ego vehicle did not finish within {end_s - depart_s:.0f} s "
                f"(mean speed below {MIN_MEAN_SPEED_KPH:g} km/h)"
            )
    stops = [s for s in stops if s["position_m"] < odometer[-1] - END_ZONE_M]
    run = DriveRun(np.array(speeds), np.array(odometer), depart_s, stops, background_teleports)
    run.failure = _check_trace(route, run)
    return run


def _stop_record(conn, t_s: float, position_m: float) -> dict[str, Any]:
    record: dict[str, Any] = {"t_s": round(t_s, 1), "position_m": round(position_m, 1), "signal": None}
    for tls_id, _link, distance, state in conn.vehicle.getNextTLS(EGO_ID):
        if distance <= STOP_AT_SIGNAL_M:
            record.update(signal=tls_id, signal_distance_m=round(float(distance), 1), signal_state=state)
        break
    return record


def _check_trace(route: Route, run: DriveRun) -> str | None:
    if len(run.speed_mps) < 3:
        return "the ego vehicle's trace has fewer than three samples"
    accel = np.diff(run.speed_mps) / STEP_LENGTH_S
    worst = int(np.argmax(np.abs(accel)))
    if abs(accel[worst]) > MAX_ACCEL_MPS2:
        return f"acceleration {accel[worst]:.2f} m/s^2 at {worst + 1} s is beyond {MAX_ACCEL_MPS2:g} m/s^2"
    length = float(np.sum(0.5 * (run.speed_mps[1:] + run.speed_mps[:-1])) * STEP_LENGTH_S)
    if length < MIN_LENGTH_FRACTION * route.length_m:
        return f"the drive covered {length:.0f} m of the route's {route.length_m:.0f} m"
    return None
