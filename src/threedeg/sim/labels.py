"""Place labels from the world's topology (the rule: threedeg.labels): the junction test at the graph's nodes of
degree ≥ 3 with their drifts' real widths, the turn test on the drift's centre-line, followed ``turn_window_m`` back
and ahead through degree-2 nodes from the nearest centre-line point. The thresholds are written to meta.json.
"""

from __future__ import annotations

import numpy as np

from threedeg.labels import LabelRule, is_turn
from threedeg.sim.network import DriftGraph

LabelConfig = LabelRule  # the simulator's settings are the rule's thresholds


def _walk(graph: DriftGraph, adj, e: int, t: float, toward_v: bool, dist: float) -> tuple[np.ndarray, float]:
    """Point reached walking ``dist`` along the centre-line from edge e at parameter t, through degree-2
    nodes; and how far it actually got (stops at junctions and dead ends)."""
    deg = graph.degree
    u, v = (int(x) for x in graph.edges[e])
    a, b = graph.nodes[u], graph.nodes[v]
    L = float(np.linalg.norm(b[:2] - a[:2]))
    here = a + t * (b - a)
    remaining = (1 - t) * L if toward_v else t * L
    node = v if toward_v else u
    done = 0.0
    for _ in range(10000):
        if remaining >= dist - done:
            target = graph.nodes[node]
            frac = (dist - done) / max(remaining, 1e-9)
            return here + frac * (target - here), dist
        done += remaining
        here = graph.nodes[node]
        if deg[node] != 2:
            return here, done
        (n1, e1), (n2, e2) = adj[node]
        nxt_e, nxt_node = (e2, n2) if e1 == e else (e1, n1)
        e = nxt_e
        remaining = float(np.linalg.norm(graph.nodes[nxt_node][:2] - here[:2]))
        node = nxt_node
    return here, done


def label_positions(graph: DriftGraph, positions: np.ndarray, config: LabelConfig = LabelConfig()
                    ) -> list[str]:
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(positions) == 0:
        return []
    deg = graph.degree
    adj = graph.adjacency()
    labels = ["straight"] * len(positions)
    junctions = np.nonzero(deg >= 3)[0]
    is_junction = np.zeros(len(positions), dtype=bool)
    for j in junctions:
        inc = [e for _, e in adj[j]]
        radius = 0.5 * float(graph.width[inc].max()) + config.junction_margin_m
        near = np.linalg.norm(positions[:, :2] - graph.nodes[j, :2], axis=1) <= radius
        # Only where the junction's floor is the floor the sensor is on (no junction seen through rock).
        near &= np.abs(positions[:, 2] - graph.nodes[j, 2]) < 6.0
        is_junction |= near
    e_idx, t_idx, _ = graph.nearest_edge(positions[:, :2])
    for i in range(len(positions)):
        if is_junction[i]:
            labels[i] = "junction"
            continue
        ahead, da = _walk(graph, adj, int(e_idx[i]), float(t_idx[i]), True, config.turn_window_m)
        behind, db = _walk(graph, adj, int(e_idx[i]), float(t_idx[i]), False, config.turn_window_m)
        if min(da, db) < config.min_arm_m:
            continue
        e = graph.edges[e_idx[i]]
        here = graph.nodes[e[0]] + t_idx[i] * (graph.nodes[e[1]] - graph.nodes[e[0]])
        if is_turn(here[:2] - behind[:2], ahead[:2] - here[:2], config)[0]:
            labels[i] = "turn"
    return labels
