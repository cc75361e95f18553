"""Long-horizon exploration: a topological graph built online and frontier selection (the paper's goal
search; the reference `explore.py` only samples undirected actions).

`ExplorationGraph` is pure bookkeeping over predicted temporal distances, tested on constructed
sequences:
  - localise: the current observation is *at* a known node when its predicted distance to it is under
    `merge_distance` (an edge joins it to the previous node: loops close here). The nodes compared are
    the current node's graph neighbourhood, and with `revisit` > 0 that many of the older nodes outside
    it, in turn, so a place reached again along another way is recognised within a few ticks;
  - grow: farther than `new_node_distance` from every compared node, the observation becomes a new node,
    linked to the current one;
  - frontier: once `patience` ticks pass without a new node, the surroundings are taken as exhausted and
    the robot heads back to the frontier: the node with the fewest graph neighbours (a dead end or the
    tip of a branch, where unseen space begins), then the fewest visits, then the fewest hops away.
`Explorer` drives a `Policy` with it: undirected samples while exploring, topological navigation along
the graph path to a frontier, and goal-directed samples once the distance head puts the goal image
within `detect_threshold` (and for `goal_hold` ticks after that, so the next ticks' higher predictions do
not cut a turn toward the goal short).
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from nomad_jax.runtime.topomap import TopoNavigator, window_distances


@dataclasses.dataclass
class ExplorationGraph:
    new_node_distance: float = 6.0
    merge_distance: float = 2.0
    patience: int = 30
    max_candidates: int = 8
    revisit: int = 0  # of the candidates, slots for older nodes outside the neighbourhood, in turn
    frames: list = dataclasses.field(default_factory=list)
    visits: list = dataclasses.field(default_factory=list)
    edges: dict = dataclasses.field(default_factory=lambda: collections.defaultdict(set))
    current: int | None = None
    since_new: int = 0
    cursor: int = 0  # the next older node `revisit` compares

    def __post_init__(self):
        if not 0 <= self.revisit < self.max_candidates:
            raise ValueError(f"revisit must be in 0 ... max_candidates - 1 = {self.max_candidates - 1}, got {self.revisit}")

    def __len__(self) -> int:
        return len(self.frames)

    def hops(self, source: int) -> dict[int, int]:
        """Graph distance (edges) from `source` to every reachable node (BFS)."""
        dist, queue = {source: 0}, collections.deque([source])
        while queue:
            n = queue.popleft()
            for m in sorted(self.edges[n]):
                if m not in dist:
                    dist[m] = dist[n] + 1
                    queue.append(m)
        return dist

    def candidates(self) -> list[int]:
        """Nodes to compare the observation against: the current one and its graph neighbourhood, nearest
        first (ties: newest first), then up to `revisit` older nodes outside it from `cursor` on, at most
        `max_candidates` in all (one compiled shape per tick)."""
        near, older = self._candidates()
        return near + older

    def _candidates(self) -> tuple[list[int], list[int]]:
        if self.current is None:
            return [], []
        h = self.hops(self.current)
        near = sorted(h, key=lambda n: (h[n], -n))[:self.max_candidates - self.revisit]
        if not self.revisit:
            return near, []
        others = sorted(set(range(len(self.frames))) - set(near))
        if not others:
            return near, []
        start = next((i for i, n in enumerate(others) if n >= self.cursor), 0)
        return near, [others[(start + i) % len(others)] for i in range(min(self.revisit, len(others)))]

    def _link(self, a: int, b: int) -> None:
        if a != b:
            self.edges[a].add(b)
            self.edges[b].add(a)

    def update(self, frame: np.ndarray, dists) -> int:
        """dists: predicted distances from the observation to `candidates()`, in order. Returns the
        current node (new, re-localised or unchanged)."""
        near, older = self._candidates()
        cand, dists = near + older, np.asarray(dists, np.float64).reshape(-1)
        if len(dists) != len(cand):
            raise ValueError(f"expected {len(cand)} distances (to nodes {cand}), got {len(dists)}")
        self.since_new += 1
        if older:  # the older nodes after those just compared come next
            self.cursor = older[-1] + 1
        if not cand or dists.min() > self.new_node_distance:
            self.frames.append(np.asarray(frame))
            self.visits.append(1)
            new = len(self.frames) - 1
            if self.current is not None:
                self._link(self.current, new)
            self.current, self.since_new = new, 0
        elif dists.min() < self.merge_distance:
            node = cand[int(np.argmin(dists))]
            self._link(self.current, node)
            if node != self.current:
                self.visits[node] += 1
            self.current = node
            # an older node seen again closes a loop even where a newer copy of the place is nearer
            for n, d in zip(older, dists[len(near):]):
                if d < self.merge_distance and n not in self.edges[node] and n != node:
                    self._link(node, n)
                    self.visits[n] += 1
        return self.current

    @property
    def exhausted(self) -> bool:
        return self.since_new >= self.patience

    def frontier(self) -> int | None:
        """The node to explore from next (see the module doc); None while the graph has one node."""
        if len(self) < 2 or self.current is None:
            return None
        h = self.hops(self.current)
        others = [n for n in h if n != self.current]
        return min(others, key=lambda n: (len(self.edges[n]), self.visits[n], h[n], -n)) if others else None

    def path(self, source: int, target: int) -> list[int]:
        """Shortest node path source -> target (both included)."""
        prev, queue = {source: None}, collections.deque([source])
        while queue:
            n = queue.popleft()
            if n == target:
                break
            for m in sorted(self.edges[n]):
                if m not in prev:
                    prev[m] = n
                    queue.append(m)
        if target not in prev:
            raise ValueError(f"node {target} is not reachable from {source}")
        out = [target]
        while prev[out[-1]] is not None:
            out.append(prev[out[-1]])
        return out[::-1]

    def arrived(self, node: int) -> None:
        """Reached a frontier: count the visit and start a fresh patience window from there."""
        self.current, self.since_new = node, 0
        self.visits[node] += 1


class Explorer:
    """Goal search with a `Policy`: `tick(frame, goal_frame)` -> (PolicyOutput, mode), mode one of
    "explore", "frontier" (returning along the graph) or "goal" (goal detected, heading for it).
    `frame` is the latest camera frame, already given to `policy.observe` (it becomes a node's image)."""

    def __init__(self, policy, graph: ExplorationGraph | None = None, detect_threshold: float = 4.0,
                 radius: int = 2, close_threshold: float = 3.0, goal_hold: int = 0):
        if goal_hold < 0:
            raise ValueError(f"goal_hold must be >= 0 ticks, got {goal_hold}")
        self.policy, self.graph = policy, graph if graph is not None else ExplorationGraph()
        self.detect, self.radius, self.close, self.hold = detect_threshold, radius, close_threshold, goal_hold
        self.route: list[int] | None = None
        self.nav: TopoNavigator | None = None
        self.held = 0  # goal-mode ticks left after the last detection

    def _detected(self, d_goal: float) -> bool:
        if d_goal < self.detect:
            self.held = self.hold
            return True
        if self.held > 0:
            self.held -= 1
            return True
        return False

    def tick(self, frame: np.ndarray, goal_frame: np.ndarray):
        p, g = self.policy, self.graph
        if self.route is None:
            cand = g.candidates()
            c, d = p.distances([goal_frame] + [g.frames[i] for i in cand], pad_to=1 + g.max_candidates)
            g.update(frame, d[1:])  # raw frames: `distances` crops and resizes them
            if self._detected(d[0]):
                return p.toward(c, d, 0), "goal"
            if g.exhausted and (target := g.frontier()) is not None:
                self.route = g.path(g.current, target)
                self.nav = TopoNavigator(len(self.route), self.radius, self.close)
            else:
                return p.explore(), "explore"
        start = self.nav.nodes().start
        c, dg, d = window_distances(p, self.nav, [g.frames[i] for i in self.route], extra=[goal_frame])
        rows = np.concatenate([dg, d])  # the contexts' rows: the goal, then the window
        if self._detected(dg[0]):
            self.route = self.nav = None
            return p.toward(c, rows, 0), "goal"
        _, sg, reached = self.nav.update(d)
        if reached:
            g.arrived(self.route[-1])
            self.route = self.nav = None
            return p.explore(), "explore"
        return p.toward(c, rows, 1 + sg - start), "frontier"
