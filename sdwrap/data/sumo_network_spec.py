"""The plain-XML description of a SUMO road network (nodes, edges with shape polylines) and
`netconvert`, which builds its lanes, junction shapes, internal lanes and connections.

Traffic enters at the fringe edges (those leaving a dead-end node) and leaves at the fringe
edges entering one; `NetworkSpec.trip_pairs` lists the (source, sink) edge pairs of the random
routes.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import shapely


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable (`sumo`, `netconvert`) from the eclipse-sumo package or PATH."""
    try:
        import sumo  # the eclipse-sumo wheel

        candidate = os.path.join(sumo.SUMO_HOME, "bin", name)
        if os.path.exists(candidate):
            return candidate
    except ImportError:
        pass
    found = shutil.which(name)
    if found is None:
        raise RuntimeError(
            f"SUMO's {name!r} executable was not found; install it with `pip install eclipse-sumo`"
        )
    return found


def run_sumo_tool(command: list[str], output: Path, folder: Path, what: str) -> Path:
    """Run a SUMO executable in `folder`; returns `output`, or raises with the tail of its
    stderr when it failed or wrote nothing."""
    result = subprocess.run(command, capture_output=True, text=True, cwd=folder)
    if result.returncode != 0 or not output.exists():
        name = Path(command[0]).name
        raise RuntimeError(f"{name} failed on {what}: {result.stderr.strip()[-2000:]}")
    return output


# ----------------------------------------------------------------------------------------------
# Plain-XML network description.


@dataclasses.dataclass
class Node:
    node_id: str
    xy: np.ndarray
    node_type: str | None = None  # "priority", "traffic_light"; None lets netconvert choose


@dataclasses.dataclass
class Edge:
    """One directed edge; shape_xy (n, 2) from the from-node to the to-node."""

    edge_id: str
    from_node: str
    to_node: str
    num_lanes: int
    speed_mps: float
    width_m: float
    priority: int
    shape_xy: np.ndarray
    spread_type: str = "right"  # "right": lanes right of the shape (two-way), "center"


@dataclasses.dataclass
class NetworkSpec:
    """A plain network; traffic_scale multiplies the traffic per entry lane (busier highways)."""

    kind: str
    traffic_scale: float = 1.0
    nodes: dict[str, Node] = dataclasses.field(default_factory=dict)
    edges: dict[str, Edge] = dataclasses.field(default_factory=dict)

    def add_node(self, xy, node_type: str | None = None) -> str:
        node_id = f"n{len(self.nodes)}"
        self.nodes[node_id] = Node(node_id, np.asarray(xy, np.float64), node_type)
        return node_id

    def add_edge(
        self,
        a: str,
        b: str,
        shape_xy,
        *,
        num_lanes: int,
        speed_mps: float,
        width_m: float,
        priority: int = 1,
        spread_type: str = "right",
    ) -> str:
        edge_id = f"e{len(self.edges)}"
        shape = np.asarray(shape_xy, np.float64)
        self.edges[edge_id] = Edge(
            edge_id, a, b, num_lanes, speed_mps, width_m, priority, shape, spread_type
        )
        return edge_id

    def add_road(self, a: str, b: str, shape_xy, *, lanes_ab: int, lanes_ba: int, **kw) -> None:
        """A two-way road: edges a->b and b->a on either side of the shared centre shape."""
        shape = np.asarray(shape_xy, np.float64)
        if lanes_ab > 0:
            self.add_edge(a, b, shape, num_lanes=lanes_ab, **kw)
        if lanes_ba > 0:
            self.add_edge(b, a, shape[::-1], num_lanes=lanes_ba, **kw)

    def degree(self) -> dict[str, int]:
        """Number of distinct neighbour nodes of every node."""
        neighbours: dict[str, set[str]] = {n: set() for n in self.nodes}
        for e in self.edges.values():
            neighbours[e.from_node].add(e.to_node)
            neighbours[e.to_node].add(e.from_node)
        return {n: len(s) for n, s in neighbours.items()}

    def roads_too_close(self, margin_m: float = 2.0) -> bool:
        """Whether two roads without a common node come closer than their half widths plus
        `margin_m` (they would cross or overlap without a junction)."""
        roads: dict[frozenset, tuple[shapely.Geometry, float]] = {}
        for e in self.edges.values():
            key = frozenset((e.from_node, e.to_node))
            half = e.num_lanes * e.width_m * (0.5 if e.spread_type == "center" else 1.0)
            line, known = roads.get(key, (shapely.LineString(e.shape_xy), 0.0))
            roads[key] = (line, max(known, half))
        items = list(roads.items())
        for i, (nodes_a, (line_a, half_a)) in enumerate(items):
            for nodes_b, (line_b, half_b) in items[i + 1 :]:
                if not nodes_a & nodes_b and line_a.distance(line_b) < half_a + half_b + margin_m:
                    return True
        return False

    def trip_pairs(self) -> list[tuple[str, str]]:
        """(source edge, sink edge) pairs: from a fringe node into the network and out again."""
        degree = self.degree()
        fringe = {n for n, d in degree.items() if d == 1}
        sources = [e for e in self.edges.values() if e.from_node in fringe]
        sinks = [e for e in self.edges.values() if e.to_node in fringe]
        return [(s.edge_id, t.edge_id) for s in sources for t in sinks if t.to_node != s.from_node]

    def write_plain_xml(self, folder: Path) -> tuple[Path, Path]:
        folder.mkdir(parents=True, exist_ok=True)
        nod, edg = folder / "net.nod.xml", folder / "net.edg.xml"
        lines = ["<nodes>"]
        for n in self.nodes.values():
            t = f' type="{n.node_type}"' if n.node_type else ""
            lines.append(f'  <node id="{n.node_id}" x="{n.xy[0]:.3f}" y="{n.xy[1]:.3f}"{t}/>')
        lines.append("</nodes>")
        nod.write_text("\n".join(lines) + "\n")
        lines = ["<edges>"]
        for e in self.edges.values():
            shape = " ".join(f"{x:.3f},{y:.3f}" for x, y in e.shape_xy)
            lines.append(
                f'  <edge id="{e.edge_id}" from="{e.from_node}" to="{e.to_node}" '
                f'numLanes="{e.num_lanes}" speed="{e.speed_mps:.2f}" width="{e.width_m:.2f}" '
                f'priority="{e.priority}" spreadType="{e.spread_type}" shape="{shape}"/>'
            )
        lines.append("</edges>")
        edg.write_text("\n".join(lines) + "\n")
        return nod, edg


def build_net(spec: NetworkSpec, folder: Path, *, internal_link_detail: int = 12) -> Path:
    """Write the plain XML and run `netconvert`; returns the path of `net.net.xml`."""
    nod, edg = spec.write_plain_xml(folder)
    net = folder / "net.net.xml"
    command = [
        sumo_binary("netconvert"),
        "--node-files", str(nod),
        "--edge-files", str(edg),
        "--output-file", str(net),
        "--no-turnarounds", "true",
        "--junctions.internal-link-detail", str(internal_link_detail),
        "--junctions.limit-turn-speed", "5.5",
        "--tls.cycle.time", "60",
        "--no-warnings", "true",
        "--xml-validation", "never",
    ]  # fmt: skip
    return run_sumo_tool(command, net, folder, str(edg))
