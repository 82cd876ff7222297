"""Drift graphs: the topology and centre-lines of a tunnel network, and the procedural generators.

A ``DriftGraph`` holds nodes (floor-level centre points, metres, Z-up) and straight edges between them;
a curved drift is a chain of degree-2 nodes. Each edge carries the cross-section of its drift (width,
wall height, arch rise, roughness). Procedural presets build a graph (then ``surface.py`` makes its surface);
mesh worlds recover one from free space (``mesh_world.py``). Trajectories and labels read only the graph.

Junctions are nodes of degree ≥ 3, dead ends nodes of degree 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from threedeg.errors import InputError


@dataclass
class DriftGraph:
    nodes: np.ndarray  # (N, 3) floor centre points
    edges: np.ndarray  # (E, 2) int node indices
    width: np.ndarray  # (E,) drift width, m
    wall_height: np.ndarray  # (E,) height of the vertical wall part (spring line), m
    arch_rise: np.ndarray  # (E,) rise of the roof above the spring line at the centre, m
    roughness: np.ndarray  # (E,) wall roughness amplitude, m
    # Geometry that is no part of the route graph (niches, cross-cut stubs): (a, b, width, height) segments.
    features: list[tuple[np.ndarray, np.ndarray, float, float]] = field(default_factory=list)

    def __post_init__(self):
        self.nodes = np.asarray(self.nodes, dtype=float).reshape(-1, 3)
        self.edges = np.asarray(self.edges, dtype=np.int64).reshape(-1, 2)
        for name in ("width", "wall_height", "arch_rise", "roughness"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=float).reshape(-1))

    @property
    def degree(self) -> np.ndarray:
        return np.bincount(self.edges.reshape(-1), minlength=len(self.nodes))

    def adjacency(self) -> list[list[tuple[int, int]]]:
        """For each node, (neighbour, edge index) in edge order (deterministic)."""
        adj: list[list[tuple[int, int]]] = [[] for _ in range(len(self.nodes))]
        for e, (u, v) in enumerate(self.edges):
            adj[u].append((int(v), e))
            adj[v].append((int(u), e))
        return adj

    def edge_lengths(self) -> np.ndarray:
        d = self.nodes[self.edges[:, 1]] - self.nodes[self.edges[:, 0]]
        return np.linalg.norm(d, axis=1)

    @property
    def total_length(self) -> float:
        return float(self.edge_lengths().sum())

    def junction_nodes(self) -> np.ndarray:
        return np.nonzero(self.degree >= 3)[0]

    def nearest_edge(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points (M, 2): index of the nearest edge (horizontal distance), its parameter t, distance."""
        a = self.nodes[self.edges[:, 0], :2]
        b = self.nodes[self.edges[:, 1], :2]
        d = b - a
        L2 = np.maximum((d * d).sum(1), 1e-12)
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        best_e = np.zeros(len(xy), dtype=np.int64)
        best_t = np.zeros(len(xy))
        best_d = np.full(len(xy), np.inf)
        for start in range(0, len(xy), 2048):  # chunks keep the (M, E) arrays small
            p = xy[start:start + 2048, None, :]
            t = np.clip(((p - a) * d).sum(-1) / L2, 0.0, 1.0)
            dist = np.linalg.norm(p - (a + t[..., None] * d), axis=-1)
            k = np.argmin(dist, axis=1)
            rows = np.arange(len(k))
            best_e[start:start + 2048] = k
            best_t[start:start + 2048] = t[rows, k]
            best_d[start:start + 2048] = dist[rows, k]
        return best_e, best_t, best_d

    def summary(self) -> dict:
        deg = self.degree
        return {"nodes": len(self.nodes), "edges": len(self.edges),
                "length_m": round(self.total_length, 2), "junctions": int((deg >= 3).sum()),
                "dead_ends": int((deg == 1).sum()),
                "width_m": [round(float(self.width.min()), 2), round(float(self.width.max()), 2)]}


# ---------------------------------------------------------------- procedural generation

@dataclass(frozen=True)
class DriftStyle:
    """Ranges the cross-section of each drift is drawn from."""
    width_m: tuple[float, float] = (4.0, 6.0)
    wall_height_m: tuple[float, float] = (2.8, 3.8)
    arch_rise_frac: tuple[float, float] = (0.15, 0.35)  # arch rise as a fraction of the width
    roughness_m: tuple[float, float] = (0.08, 0.25)
    ramp_prob: float = 0.15  # chance that a drift slopes
    ramp_grade: tuple[float, float] = (0.04, 0.12)  # rise over run
    niche_prob: float = 0.04  # chance per 4 m step of a short niche off the wall
    rough_prob: float = 0.3  # chance that a drift has a rough cross-section instead of an arched one
    chamber_prob: float = 0.35  # chance that a junction is cut wider than its drifts
    # Widenings away from junctions. Real drifts are cut wide at bends (turning room, overbreak past the corner)
    # and have passing bays on straights; without them every wide place a network sees is a junction, and a
    # classifier trained on it calls any bay a junction. 0 draws nothing, so presets without them are unchanged.
    bend_bay_prob: float = 0.0  # chance that a turn is cut wider (a bay at the corner or a stub past it)
    passing_bay_prob: float = 0.0  # chance per step of a passing bay on one side of a straight drift


@dataclass(frozen=True)
class GrowthConfig:
    """Random growth of a branching network (the ``tunnel`` preset)."""
    target_length_m: float = 250.0
    step_m: tuple[float, float] = (3.5, 5.0)
    drift_length_m: tuple[float, float] = (15.0, 35.0)
    heading_walk_deg: float = 4.0  # heading random walk per step (gentle bends)
    # What ends a drift: junction types and their weights, a turn, a dead end.
    events: tuple[tuple[str, float], ...] = (("T", 0.35), ("X", 0.12), ("Y", 0.18), ("turn", 0.2),
                                             ("end", 0.15))
    clearance_m: float = 5.0  # rock left between unconnected drifts
    style: DriftStyle = DriftStyle()


def _floor_direction(heading: float) -> np.ndarray:
    """Unit vector in the floor plane at `heading` (radians from x)."""
    return np.array([np.cos(heading), np.sin(heading), 0.0])


class _Builder:
    def __init__(self, rng: np.random.Generator, style: DriftStyle):
        self.rng = rng
        self.style = style
        self.nodes: list[np.ndarray] = []
        self.edges: list[tuple[int, int]] = []
        self.section: list[tuple[float, float, float, float]] = []
        self.features: list[tuple[np.ndarray, np.ndarray, float, float]] = []

    def node(self, p) -> int:
        self.nodes.append(np.asarray(p, dtype=float))
        return len(self.nodes) - 1

    def draw_section(self, width: float | None = None) -> tuple[float, float, float, float]:
        s, r = self.style, self.rng
        w = float(r.uniform(*s.width_m)) if width is None else width
        if r.random() < s.rough_prob:
            # A rough (blasted, unsupported) drift: a flat, broken roof and walls twice as rough.
            return (w, float(r.uniform(*s.wall_height_m)) + 0.3, w * 0.04,
                    2.0 * float(r.uniform(*s.roughness_m)))
        return (w, float(r.uniform(*s.wall_height_m)), w * float(r.uniform(*s.arch_rise_frac)),
                float(r.uniform(*s.roughness_m)))

    def edge(self, u: int, v: int, section) -> None:
        self.edges.append((u, v))
        self.section.append(section)

    def maybe_chamber(self, node: int, heading: float, section) -> None:
        """Some junctions are cut wider than their drifts (a turning bay, a loading point)."""
        if self.rng.random() >= self.style.chamber_prob:
            return
        p = self.nodes[node]
        w = section[0] * float(self.rng.uniform(1.3, 1.8))
        half_len = 0.5 * section[0] * float(self.rng.uniform(0.6, 1.2))
        h = heading + float(self.rng.uniform(-0.6, 0.6))
        d = _floor_direction(h) * half_len
        self.features.append((p - d, p + d, w, section[1] + float(self.rng.uniform(0.0, 0.8))))

    def maybe_bend_bay(self, corner: np.ndarray, heading_in: float, turn: float, section) -> None:
        """A turn cut wider: a bay on the outside of the corner, or the drift driven on past it (a dead-end
        stub the route does not enter). Neither is part of the route graph, so the labels stay 'turn'."""
        if self.style.bend_bay_prob <= 0.0 or self.rng.random() >= self.style.bend_bay_prob:
            return
        w, h = section[0], section[1]
        ahead = _floor_direction(heading_in)
        if self.rng.random() < 0.5:
            # Overbreak: the incoming drift goes on 1–3 m past the far wall. Deeper, and a mesh world's skeleton
            # would keep it as a branch (mesh_world.MeshWorldConfig.spur_m, 3 m) and label the corner a junction.
            depth = float(self.rng.uniform(1.0, 3.0))
            self.features.append((corner, corner + ahead * (0.5 * w + depth), w * float(self.rng.uniform(0.7, 1.0)),
                                  h * float(self.rng.uniform(0.8, 1.0))))
            return
        # A bay on the outer side of the corner, 1–2.5 widths long along the incoming drift, before the corner.
        outer = -np.sign(turn)
        side = _floor_direction(heading_in + outer * np.pi / 2)
        centre = corner + side * (w * float(self.rng.uniform(0.4, 0.8))) - ahead * (0.5 * w)
        half = 0.5 * w * float(self.rng.uniform(1.0, 2.5))
        self.features.append((centre - ahead * half, centre + ahead * half, w * float(self.rng.uniform(1.3, 2.0)),
                              h + float(self.rng.uniform(0.0, 0.6))))

    def maybe_passing_bay(self, a: np.ndarray, b: np.ndarray, heading: float, section) -> None:
        """A passing bay: the drift widened on one side over 5–10 m of a straight."""
        if self.style.passing_bay_prob <= 0.0 or self.rng.random() >= self.style.passing_bay_prob:
            return
        w = section[0]
        side = self.rng.choice([-1.0, 1.0])
        n = _floor_direction(heading + side * np.pi / 2)
        d = _floor_direction(heading) * (0.5 * float(self.rng.uniform(5.0, 10.0)))
        c = 0.5 * (a + b) + n * (w * float(self.rng.uniform(0.3, 0.5)))
        self.features.append((c - d, c + d, w * float(self.rng.uniform(1.0, 1.4)), section[1]))

    def maybe_niche(self, p: np.ndarray, heading: float, section) -> None:
        if self.rng.random() >= self.style.niche_prob:
            return
        side = self.rng.choice([-1.0, 1.0])
        n = _floor_direction(heading + side * np.pi / 2)
        w = section[0]
        depth = float(self.rng.uniform(1.5, 3.5))
        a = p + n * (0.3 * w)
        self.features.append((a, a + n * (0.5 * w + depth), float(self.rng.uniform(1.5, 3.0)),
                              float(self.rng.uniform(2.0, section[1]))))

    def graph(self) -> DriftGraph:
        sec = np.asarray(self.section, dtype=float).reshape(-1, 4)
        return DriftGraph(np.asarray(self.nodes), np.asarray(self.edges), sec[:, 0], sec[:, 1], sec[:, 2],
                          sec[:, 3], self.features)


def _segment_distance_2d(p0, p1, q0, q1) -> float:
    """Smallest distance between two 2-D segments (sampled; exact enough for clearance checks)."""
    ts = np.linspace(0.0, 1.0, 9)
    P = p0[None, :2] + ts[:, None] * (p1[:2] - p0[:2])[None]
    d = q1[:2] - q0[:2]
    L2 = max(float(d @ d), 1e-12)
    t = np.clip(((P - q0[:2]) @ d) / L2, 0, 1)
    return float(np.min(np.linalg.norm(P - (q0[:2] + t[:, None] * d), axis=1)))


class _Growth:
    """One run of ``grow_network``: the builder, the open drift ends still to grow, the drift length so far."""

    def __init__(self, config: GrowthConfig, rng: np.random.Generator):
        self.config, self.rng = config, rng
        self.b = _Builder(rng, config.style)
        start = self.b.node([0.0, 0.0, 0.0])
        heading0 = float(rng.uniform(-np.pi, np.pi))
        self.frontier = [(start, heading0, self.b.draw_section(), 0)]
        self.total = 0.0

    def graph_near(self, start: int, limit: float) -> set[int]:
        """Nodes within ``limit`` metres of ``start`` along the drifts (Dijkstra on the small graph)."""
        b = self.b
        adj: dict[int, list[tuple[int, float]]] = {}
        for u, v in b.edges:
            d = float(np.linalg.norm(b.nodes[u] - b.nodes[v]))
            adj.setdefault(u, []).append((v, d))
            adj.setdefault(v, []).append((u, d))
        best = {start: 0.0}
        todo = [(0.0, start)]
        while todo:
            todo.sort()
            d0, u = todo.pop(0)
            for v, d in adj.get(u, []):
                if d0 + d < limit and d0 + d < best.get(v, np.inf):
                    best[v] = d0 + d
                    todo.append((d0 + d, v))
        return set(best)

    def collides(self, p_from, p_to, from_node, width) -> bool:
        # Drifts connected to the start within a few widths along the network may come close to it (they
        # meet it at a junction or a bend); any other drift must stay a rock pillar away.
        config, b = self.config, self.b
        limit = 2.0 * (width + config.style.width_m[1] + config.clearance_m)
        near = self.graph_near(from_node, limit)
        for (u, v), sec in zip(b.edges, b.section):
            if u in near or v in near:
                continue
            if _segment_distance_2d(p_from, p_to, b.nodes[u], b.nodes[v]) < 0.5 * (width + sec[0]) + \
                    config.clearance_m:
                return True
        return False

    def drift(self, node: int, heading: float, section) -> tuple[int, float, bool]:
        """Grow one drift from ``node`` in gentle bends, maybe on a ramp: (its end, heading there, blocked)."""
        config, rng, b = self.config, self.rng, self.b
        length = float(rng.uniform(*config.drift_length_m))
        grade = 0.0
        if rng.random() < config.style.ramp_prob:
            grade = float(rng.uniform(*config.style.ramp_grade)) * float(rng.choice([-1.0, 1.0]))
        run = 0.0
        cur = node
        while run < length:
            step = float(rng.uniform(*config.step_m))
            heading += np.radians(rng.normal(0.0, config.heading_walk_deg))
            p = b.nodes[cur] + np.array([np.cos(heading) * step, np.sin(heading) * step, grade * step])
            if self.collides(b.nodes[cur], p, cur, section[0]):
                return cur, heading, True
            nxt = b.node(p)
            b.edge(cur, nxt, section)
            b.maybe_niche(0.5 * (b.nodes[cur] + p), heading, section)
            b.maybe_passing_bay(b.nodes[cur], p, heading, section)
            cur = nxt
            run += step
            self.total += step
        return cur, heading, False

    def turn(self, cur: int, heading: float, section, depth: int) -> None:
        """A turn of 50–100°, cut over two nodes so that it is a bend, not a kink; its end joins the frontier."""
        config, rng, b = self.config, self.rng, self.b
        turn = np.radians(rng.uniform(50, 100)) * rng.choice([-1.0, 1.0])
        heading_in = heading
        for k, frac in enumerate((0.5, 0.5)):
            if k == 1:  # the corner is the middle node of the bend
                b.maybe_bend_bay(b.nodes[cur], heading_in, turn, section)
            heading += frac * turn
            step = float(rng.uniform(*config.step_m))
            p = b.nodes[cur] + np.array([np.cos(heading) * step, np.sin(heading) * step, 0.0])
            if self.collides(b.nodes[cur], p, cur, section[0]):
                return
            nxt = b.node(p)
            b.edge(cur, nxt, section)
            cur = nxt
        self.frontier.append((cur, heading, section, depth + 1))

    def junction(self, event: str, cur: int, heading: float, section, depth: int) -> None:
        """A T, X or Y junction at ``cur``: its branches join the frontier (straight on keeps the section)."""
        rng, b = self.rng, self.b
        b.maybe_chamber(cur, heading, section)
        if event == "T":
            branches = [heading + np.pi / 2, heading - np.pi / 2]
            if rng.random() < 0.5:  # a T seen along its stem, or a side branch off a straight drift
                branches = [heading, branches[int(rng.integers(0, 2))]]
        elif event == "X":
            branches = [heading, heading + np.pi / 2, heading - np.pi / 2]
        else:  # Y: two branches splayed by 25–50° either side
            spread = np.radians(rng.uniform(25, 50))
            branches = [heading + spread, heading - spread]
        for h in branches:
            h = float(h + np.radians(rng.normal(0, 6)))
            new_section = section if abs(np.angle(np.exp(1j * (h - heading)))) < 0.3 else b.draw_section()
            self.frontier.append((cur, h, new_section, depth + 1))


def grow_network(config: GrowthConfig, rng: np.random.Generator) -> DriftGraph:
    """Grow drifts from an entrance: gentle bends, then a junction (T/X/Y), a turn or a dead end."""
    growth = _Growth(config, rng)
    events, weights = zip(*config.events)
    weights = np.asarray(weights) / np.sum(weights)
    guard = 0
    while growth.frontier and growth.total < config.target_length_m and guard < 400:
        guard += 1
        # Breadth first keeps the network compact; a random pick among the oldest two adds variety.
        k = 0 if len(growth.frontier) == 1 else int(rng.integers(0, min(2, len(growth.frontier))))
        node, heading, section, depth = growth.frontier.pop(k)
        cur, heading, blocked = growth.drift(node, heading, section)
        if blocked or cur == node:
            continue
        event = events[int(rng.choice(len(events), p=weights))]
        if depth == 0 and event == "end":
            event = "T"  # the entrance drift always leads somewhere
        if event == "turn":
            growth.turn(cur, heading, section, depth)
        elif event != "end":
            growth.junction(event, cur, heading, section, depth)
    if len(growth.b.edges) < 2:
        raise InputError("procedural network: growth produced no drifts (try another seed)")
    return growth.b.graph()


def t_junction(rng: np.random.Generator, style: DriftStyle, main_m: float = 36.0, branch_m: float = 18.0,
               bend_deg: float = 0.0) -> DriftGraph:
    """A straight drift with one perpendicular branch in the middle (the ``t-junction`` preset)."""
    b = _Builder(rng, style)
    sec_main = b.draw_section()
    sec_branch = b.draw_section()
    step = 4.0
    n_half = max(1, round(main_m / 2 / step))
    heading = 0.0
    chain = [b.node([-n_half * step, 0.0, 0.0])]
    pos = b.nodes[chain[0]].copy()
    for i in range(2 * n_half):
        if i >= n_half:
            heading += np.radians(bend_deg) / n_half
        pos = pos + step * np.array([np.cos(heading), np.sin(heading), 0.0])
        if i == n_half - 1:
            pos = np.array([0.0, 0.0, 0.0])
        chain.append(b.node(pos))
        b.edge(chain[-2], chain[-1], sec_main)
    junction = chain[n_half]
    prev = junction
    n_branch = max(1, round(branch_m / step))
    for i in range(1, n_branch + 1):
        nxt = b.node([0.0, i * step, 0.0])
        b.edge(prev, nxt, sec_branch)
        prev = nxt
    return b.graph()


def _stub(b: _Builder, start: int, heading: float, length: float, section, step: float) -> None:
    """A straight dead-end drift of `length` from node `start`."""
    cur, done = start, 0.0
    while done < length - 1e-6:
        d = min(step, length - done)
        nxt = b.node(b.nodes[cur] + d * np.array([np.cos(heading), np.sin(heading), 0.0]))
        b.edge(cur, nxt, section)
        cur, done = nxt, done + d


def crosscut_drift(rng: np.random.Generator, style: DriftStyle, length_m: tuple[float, float] = (50.0, 80.0),
                   stub_m: tuple[float, float] = (5.0, 12.0), spacing_m: tuple[float, float] = (10.0, 18.0),
                   cross_prob: float = 0.3) -> DriftGraph:
    """A drift with short dead-end crosscuts off it (the ``crosscuts`` preset): junctions whose side arms are
    5–12 m stubs, on alternating sides every 10–18 m, some crossing the drift (a stub either side). Real drives
    have such junctions (a real mine mesh's branch, a pillar grid's short arms); the other presets' branches are
    15 m and longer."""
    b = _Builder(rng, style)
    sec = b.draw_section()
    step = 3.0
    n = round(rng.uniform(*length_m) / step)
    heading = float(rng.uniform(-np.pi, np.pi))
    grade = float(rng.uniform(-0.03, 0.03))
    chain, headings = [b.node([0.0, 0.0, 0.0])], [heading]
    for _ in range(n):
        heading += np.radians(rng.normal(0, 4))
        chain.append(b.node(b.nodes[chain[-1]] + step * np.array([np.cos(heading), np.sin(heading), grade])))
        headings.append(heading)
        b.edge(chain[-2], chain[-1], sec)
        b.maybe_niche(0.5 * (b.nodes[chain[-2]] + b.nodes[chain[-1]]), heading, sec)
    k = round(rng.uniform(8.0, 16.0) / step)
    side = float(rng.choice([-1.0, 1.0]))
    while k < n - 2:
        for s in [side, -side] if rng.random() < cross_prob else [side]:
            sec_s = b.draw_section(width=float(rng.uniform(0.8, 1.0)) * sec[0])
            h = headings[k] + s * np.radians(rng.uniform(60, 120))
            _stub(b, chain[k], h, float(rng.uniform(*stub_m)), sec_s, step)
        side = -side
        k += max(2, round(rng.uniform(*spacing_m) / step))
    return b.graph()


def tiny_tunnel(rng: np.random.Generator, style: DriftStyle) -> DriftGraph:
    """≈40 m drift with a bend and a Y/T branch of ≈15 m: ≈70 m of travel with the return."""
    b = _Builder(rng, style)
    sec = b.draw_section()
    heading = float(rng.uniform(-0.3, 0.3))
    cur = b.node([0.0, 0.0, 0.0])
    nodes = [cur]
    grade = float(rng.uniform(-0.05, 0.05))
    for i in range(10):
        if i == 6:
            heading += np.radians(rng.uniform(45, 65)) * rng.choice([-1.0, 1.0])
        heading += np.radians(rng.normal(0, 3))
        p = b.nodes[cur] + 4.0 * np.array([np.cos(heading), np.sin(heading), grade])
        nxt = b.node(p)
        b.edge(cur, nxt, sec)
        b.maybe_niche(0.5 * (b.nodes[cur] + p), heading, sec)
        cur = nxt
        nodes.append(cur)
    j = nodes[4]
    d = b.nodes[nodes[5]] - b.nodes[nodes[3]]
    h_main = float(np.arctan2(d[1], d[0]))
    h = h_main + float(rng.choice([-1.0, 1.0])) * np.radians(rng.uniform(60, 95))
    sec_b = b.draw_section()
    cur = j
    for _ in range(4):
        h += np.radians(rng.normal(0, 4))
        p = b.nodes[cur] + 3.8 * np.array([np.cos(h), np.sin(h), 0.0])
        nxt = b.node(p)
        b.edge(cur, nxt, sec_b)
        cur = nxt
    return b.graph()


def corridor(rng: np.random.Generator, style: DriftStyle, length_m: float = 150.0) -> DriftGraph:
    """A narrow linear passage with gentle bends and one sharper turn."""
    b = _Builder(rng, style)
    sec = b.draw_section()
    heading = 0.0
    cur = b.node([0.0, 0.0, 0.0])
    n = round(length_m / 5.0)
    turn_at = int(rng.integers(n // 3, 2 * n // 3))
    grade = 0.0
    for i in range(n):
        heading += np.radians(rng.normal(0, 3.5))
        if i in (turn_at, turn_at + 1):
            heading += np.radians(35) * (1 if turn_at % 2 else -1)
        if i % 10 == 0:
            grade = float(rng.choice([0.0, 0.0, 0.06, -0.06]))
            sec = (float(np.clip(sec[0] * float(rng.uniform(0.9, 1.1)), *style.width_m)), *sec[1:])
        p = b.nodes[cur] + 5.0 * np.array([np.cos(heading), np.sin(heading), grade])
        nxt = b.node(p)
        b.edge(cur, nxt, sec)
        b.maybe_niche(0.5 * (b.nodes[cur] + p), heading, sec)
        cur = nxt
    return b.graph()


def room_and_pillar(rng: np.random.Generator, style: DriftStyle, nx: int = 4, ny: int = 3,
                    pitch_m: tuple[float, float] = (26.0, 34.0), drop_frac: float = 0.2) -> DriftGraph:
    """A jittered grid of wide drifts (the ``mine`` preset): many X and T junctions, few features."""
    b = _Builder(rng, style)
    px = np.cumsum(np.r_[0.0, rng.uniform(*pitch_m, size=nx - 1)])
    py = np.cumsum(np.r_[0.0, rng.uniform(*pitch_m, size=ny - 1)])
    ids = np.zeros((nx, ny), dtype=int)
    for i in range(nx):
        for j in range(ny):
            ids[i, j] = b.node([px[i] + rng.normal(0, 1.5), py[j] + rng.normal(0, 1.5), 0.0])
    candidates = [(ids[i, j], ids[i + 1, j]) for i in range(nx - 1) for j in range(ny)]
    candidates += [(ids[i, j], ids[i, j + 1]) for i in range(nx) for j in range(ny - 1)]
    keep = [bool(rng.random() >= drop_frac) for _ in candidates]
    # Keep the grid connected: a spanning tree of the candidate edges is always kept.
    parent = list(range(len(b.nodes)))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    order = rng.permutation(len(candidates))
    for k in order:
        u, v = candidates[k]
        if find(u) != find(v):
            parent[find(u)] = find(v)
            keep[k] = True
    sections = {}
    for k, (u, v) in enumerate(candidates):
        if not keep[k]:
            continue
        # Rows and columns of the grid keep their width, as a drift is driven at one width.
        horizontal = k < (nx - 1) * ny
        line = ("h", k % ny) if horizontal else ("v", (k - (nx - 1) * ny) // (ny - 1))
        if line not in sections:
            sections[line] = b.draw_section()
        # Each grid edge is split in two so that long drifts are not a single straight segment.
        mid = 0.5 * (b.nodes[u] + b.nodes[v])
        d = b.nodes[v] - b.nodes[u]
        n = np.array([-d[1], d[0], 0.0]) / max(np.linalg.norm(d[:2]), 1e-9)
        m = b.node(mid + n * rng.normal(0, 1.0))
        b.edge(u, m, sections[line])
        b.edge(m, v, sections[line])
    # A few stub dead ends off the outer nodes make entrances and cul-de-sacs.
    deg = np.bincount(np.asarray(b.edges).reshape(-1), minlength=len(b.nodes))
    outer = [ids[0, j] for j in range(ny)] + [ids[nx - 1, j] for j in range(ny)]
    for u in outer:
        if deg[u] < 4 and rng.random() < 0.5:
            p = b.nodes[u]
            centre = np.array([px.mean(), py.mean(), 0.0])
            d = p - centre
            d[2] = 0
            d /= max(np.linalg.norm(d), 1e-9)
            v = b.node(p + d * rng.uniform(8, 14))
            b.edge(u, v, b.draw_section())
    return b.graph()
