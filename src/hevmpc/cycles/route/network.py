"""A route as a SUMO network and the per-drive SUMO inputs (signal programs, demand).

The arterial runs along the x axis, one edge per segment (``a0``, ``a1``, ...), one way, in the
direction of travel. Each signalised intersection gets a two-way cross street of one lane per
direction (``c<k>_sn_in`` south to the junction, ``c<k>_sn_out`` on to the north, and the same
``_ns_`` north to south).
``netconvert`` builds the network once per route; only the signal programs (offsets) and the
demand change from drive to drive, so they are SUMO additional and route files written per
drive. Every file goes into a temporary folder owned by the caller.
"""

from __future__ import annotations

import itertools
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from hevmpc.cycles.cycle import KPH_TO_MPS
from hevmpc.cycles.route.model import ALL_RED_S, YELLOW_S, Route, Signal
from hevmpc.cycles.route.sumo_tools import SumoError, SumoTools
from hevmpc.cycles.route.variation import BACKGROUND_DRIVER, EGO_EMERGENCY_DECEL_MPS2, DriveSettings

CROSS_STREET_M = 150.0
"""Length of each arm of a cross street: room for a queue of some 20 cars."""
CROSS_SPEED_KPH = 50.0
CROSS_LANES = 1
NETCONVERT_TIMEOUT_S = 120.0
"""A 50 km route builds in about a second; far beyond that netconvert is hung."""
NETCONVERT_OPTIONS = (
    "--no-turnarounds",
    "true",
    "--offset.disable-normalization",
    "true",
    "--geometry.remove",
    "false",
    "--no-warnings",
    "true",
)

ROUTE_PHASE, CROSS_PHASE, NEVER = "route", "cross", "never"
"""Which phase serves a signalised link. Every link from the arterial is served in its phase
(the arterial is one way: nothing opposes its turns), the cross street's through movements in
the cross phase; ``NEVER`` for turns from the cross street, which no vehicle of the model takes."""


def edge_id(segment: int) -> str:
    """SUMO id of the arterial edge of segment ``segment`` (counted from 0)."""
    return f"a{segment}"


def node_id(index: int) -> str:
    """SUMO id of arterial junction ``index``: node 0 starts the route, node k ends segment k - 1."""
    return f"n{index}"


def signal_nodes(route: Route) -> list[int]:
    """Nodes with a signal: node k ends segment k - 1."""
    return [k for k, s in enumerate(route.segments, start=1) if s.signal is not None]


def cross_edges(node: int) -> dict[str, tuple[str, str]]:
    """The two through movements of the cross street at a node: direction -> (in edge, out edge)."""
    return {d: (f"c{node}_{d}_in", f"c{node}_{d}_out") for d in ("sn", "ns")}


@dataclass(frozen=True)
class Network:
    """A built network: its file and, per signal, which phase serves each of its links."""

    net_file: Path
    link_phases: dict[str, tuple[str, ...]]
    """Signal (node id) -> phase serving each link, in SUMO link-index order."""
    last_edge_length_m: float
    """Length of the last arterial edge as netconvert built it (junction shapes cut edges)."""
    last_edge_lanes: int


def _plain_xml(route: Route) -> tuple[str, str]:
    nodes = ET.Element("nodes")
    edges = ET.Element("edges")
    x = 0.0
    ET.SubElement(nodes, "node", id=node_id(0), x="0.00", y="0.00", type="priority")
    for i, seg in enumerate(route.segments):
        x += seg.length_m
        end = i + 1
        kind = "traffic_light" if seg.signal is not None else "priority"
        ET.SubElement(nodes, "node", id=node_id(end), x=f"{x:.2f}", y="0.00", type=kind)
        ET.SubElement(
            edges,
            "edge",
            id=edge_id(i),
            attrib={"from": node_id(i), "to": node_id(end)},
            numLanes=str(seg.lanes),
            speed=f"{seg.speed_limit_kph * KPH_TO_MPS:.4f}",
            priority="10",
        )
        if seg.signal is not None:
            south, north = f"{node_id(end)}s", f"{node_id(end)}n"
            ET.SubElement(nodes, "node", id=south, x=f"{x:.2f}", y=f"{-CROSS_STREET_M:.2f}", type="priority")
            ET.SubElement(nodes, "node", id=north, x=f"{x:.2f}", y=f"{CROSS_STREET_M:.2f}", type="priority")
            legs = {"sn": (south, node_id(end), north), "ns": (north, node_id(end), south)}
            for direction, (e_in, e_out) in cross_edges(end).items():
                a, b, c = legs[direction]
                for eid, frm, to in ((e_in, a, b), (e_out, b, c)):
                    ET.SubElement(
                        edges,
                        "edge",
                        id=eid,
                        attrib={"from": frm, "to": to},
                        numLanes=str(CROSS_LANES),
                        speed=f"{CROSS_SPEED_KPH * KPH_TO_MPS:.4f}",
                        priority="5",
                    )
    return _xml_text(nodes), _xml_text(edges)


def _xml_text(element: ET.Element) -> str:
    ET.indent(element)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(element, encoding="unicode") + "\n"


def build_network(route: Route, folder: Path, tools: SumoTools) -> Network:
    """Write the plain network files into ``folder`` and build ``route.net.xml`` with netconvert."""
    node_text, edge_text = _plain_xml(route)
    (folder / "route.nod.xml").write_text(node_text)
    (folder / "route.edg.xml").write_text(edge_text)
    net_file = folder / "route.net.xml"
    cmd = [
        str(tools.netconvert),
        "--node-files",
        str(folder / "route.nod.xml"),
        "--edge-files",
        str(folder / "route.edg.xml"),
        "--output-file",
        str(net_file),
        *NETCONVERT_OPTIONS,
    ]
    try:
        done = subprocess.run(
            cmd, capture_output=True, text=True, timeout=NETCONVERT_TIMEOUT_S, cwd=folder, check=False
        )
    except subprocess.TimeoutExpired:
        raise SumoError(f"netconvert did not finish within {NETCONVERT_TIMEOUT_S:g} s") from None
    except OSError as exc:
        raise SumoError(f"cannot run netconvert ({tools.netconvert}): {exc}") from None
    if done.returncode != 0 or not net_file.exists():
        tail = (done.stderr or done.stdout).strip().splitlines()[-5:]
        raise SumoError(f"netconvert failed (exit {done.returncode}): {' | '.join(tail)}")
    return _read_network(route, net_file)


def _read_network(route: Route, net_file: Path) -> Network:
    root = ET.parse(net_file).getroot()
    route_edges = {edge_id(i) for i in range(len(route.segments))}
    cross_served = set()
    for k in signal_nodes(route):
        cross_served |= set(cross_edges(k).values())
    links: dict[str, dict[int, str]] = {}
    for conn in root.iter("connection"):
        tl = conn.get("tl")
        if tl is None or conn.get("from", "").startswith(":"):
            continue
        pair = (conn.get("from"), conn.get("to"))
        if pair[0] in route_edges:  # on along the arterial or right out of it
            phase = ROUTE_PHASE
        elif pair in cross_served:
            phase = CROSS_PHASE
        else:
            phase = NEVER
        links.setdefault(tl, {})[int(conn.get("linkIndex", "-1"))] = phase
    link_phases = {}
    for tl, by_index in links.items():
        if sorted(by_index) != list(range(len(by_index))):
            raise SumoError(f"{net_file.name}: signal {tl} has gaps in its link indices")
        link_phases[tl] = tuple(by_index[i] for i in range(len(by_index)))
    expected = {node_id(k) for k in signal_nodes(route)}
    if set(link_phases) != expected:
        raise SumoError(
            f"{net_file.name}: signals {sorted(link_phases)} differ from the route's {sorted(expected)}"
        )
    last = edge_id(len(route.segments) - 1)
    lanes = [lane for e in root.iter("edge") if e.get("id") == last for lane in e.iter("lane")]
    return Network(net_file, link_phases, float(lanes[0].get("length", "0")), len(lanes))


def _state(phases: tuple[str, ...], serve: str, char: str) -> str:
    return "".join(char if p == serve else "r" for p in phases)


def signal_programs_xml(route: Route, network: Network, offsets_s: list[float]) -> str:
    """A fixed-time program per signal with the given offsets (one per signal, in route order).

    Cycle: route green, route amber, all red, cross green, cross amber, all red (model.Signal).
    """
    root = ET.Element("additional")
    signals = [(k, s.signal) for k, s in enumerate(route.segments, start=1) if s.signal is not None]
    if len(offsets_s) != len(signals):
        raise ValueError(f"{len(offsets_s)} offsets for {len(signals)} signals")
    for (k, signal), offset in zip(signals, offsets_s, strict=True):
        assert isinstance(signal, Signal)
        tl = node_id(k)
        phases = network.link_phases[tl]
        logic = ET.SubElement(
            root, "tlLogic", id=tl, type="static", programID="hevmpc", offset=f"{offset % signal.cycle_s:.3f}"
        )
        for duration, state in (
            (signal.route_green_s, _state(phases, ROUTE_PHASE, "G")),
            (YELLOW_S, _state(phases, ROUTE_PHASE, "y")),
            (ALL_RED_S, "r" * len(phases)),
            (signal.cross_green_s, _state(phases, CROSS_PHASE, "G")),
            (YELLOW_S, _state(phases, CROSS_PHASE, "y")),
            (ALL_RED_S, "r" * len(phases)),
        ):
            ET.SubElement(logic, "phase", duration=f"{duration:.3f}", state=state)
    return _xml_text(root)


EGO_ID = "ego"
END_STOP_MARGIN_M = 2.0
"""The ego vehicle stops this short of the end of the last edge, where its trace ends."""
END_STOP_DURATION_S = 5.0


def _flow(root: ET.Element, fid: str, frm: str, to: str, veh_per_h: float, end_s: float) -> None:
    if veh_per_h <= 0:
        return
    ET.SubElement(
        root,
        "flow",
        id=fid,
        type="background",
        begin="0",
        end=f"{end_s:.0f}",
        period=f"exp({veh_per_h / 3600.0:.6f})",  # Poisson arrivals at this rate per second
        attrib={"from": frm, "to": to},
        departLane="random",
        departSpeed="max",
    )


def demand_xml(route: Route, network: Network, settings: DriveSettings, end_s: float) -> str:
    """Background flows and the ego vehicle for one drive (a SUMO route file).

    The arterial carries about ``demand x lanes`` on every segment (``lanes`` of the narrowest
    segment between two signals, so that no stretch is overloaded): a through flow over the
    whole route (``through_share`` of the demand of the narrowest segment) and local traffic.
    Local cars enter on the arterial just after a signal (turned in from a side street) and
    leave it at a stop line further on, whatever its colour (a right turn, allowed on red in
    Korea): half of the rest of the demand drives two stretches between signals, so that queues
    at a signal hold most of the traffic, and one-stretch cars top each stretch up. Cross
    streets carry ``cross_veh_per_h`` each way, straight across.
    """
    traffic = route.traffic
    root = ET.Element("routes")
    background = {"id": "background", "vClass": "passenger"} | {
        k: str(v) for k, v in BACKGROUND_DRIVER.items()
    }
    ET.SubElement(root, "vType", attrib=background)
    ego_type = {
        "id": "ego",
        "vClass": "passenger",
        "speedDev": "0",
        "color": "1,0,0",
        "accel": f"{settings.accel_mps2:g}",
        "decel": f"{settings.decel_mps2:g}",
        "emergencyDecel": f"{EGO_EMERGENCY_DECEL_MPS2:g}",
        "sigma": f"{settings.sigma:g}",
        "tau": f"{settings.tau_s:g}",
        "speedFactor": f"{settings.speed_factor:g}",
    }
    ET.SubElement(root, "vType", attrib=ego_type)
    n_seg = len(route.segments)
    demand = settings.arterial_veh_per_h_per_lane
    lanes = [s.lanes for s in route.segments]
    through = traffic.through_share * demand * min(lanes)
    _flow(root, "through", edge_id(0), edge_id(n_seg - 1), through, end_s)
    bounds = [0, *signal_nodes(route), n_seg]
    stretches = list(itertools.pairwise(bounds))
    targets = [demand * min(lanes[a:b]) for a, b in stretches]
    two = [max(0.0, (min(targets[i : i + 2]) - through) / 2) for i in range(len(stretches) - 1)] + [0.0]
    for i, (start, stop) in enumerate(stretches):
        before = two[i - 1] if i > 0 else 0.0
        one = targets[i] - through - two[i] - before
        _flow(root, f"local{start}", edge_id(start), edge_id(stop - 1), one, end_s)
        if two[i] > 0:
            _flow(root, f"local{start}x2", edge_id(start), edge_id(stretches[i + 1][1] - 1), two[i], end_s)
    for k in signal_nodes(route):
        for direction, (e_in, e_out) in cross_edges(k).items():
            _flow(root, f"cross{k}{direction}", e_in, e_out, settings.cross_veh_per_h, end_s)
    ego = ET.SubElement(
        root,
        "vehicle",
        id=EGO_ID,
        type="ego",
        depart=f"{settings.ego_depart_s:.0f}",
        departLane="best",
        departSpeed="0",
        departPos="base",
    )
    ET.SubElement(ego, "route", edges=" ".join(edge_id(i) for i in range(n_seg)))
    ET.SubElement(
        ego,
        "stop",
        lane=f"{edge_id(n_seg - 1)}_0",
        endPos=f"{network.last_edge_length_m - END_STOP_MARGIN_M:.2f}",
        duration=f"{END_STOP_DURATION_S:g}",
    )
    return _xml_text(root)
