"""Procedural floor plans (pure NumPy): a grid of rooms joined by doorways along a random spanning tree
plus a few loops, each room with its own wall / floor textures, paintings and an obstacle.

World frame: x east, y north (metres), yaw counter-clockwise from +x. MiniWorld's (x, z) is (x, -y).
"""

from __future__ import annotations

import dataclasses

import numpy as np

WALL_TEXTURES = ("brick_wall", "wood", "concrete", "marble", "stucco", "cinder_blocks", "drywall",
                 "wood_planks", "concrete_tiles", "metal_grill", "picket_fence", "rock")
FLOOR_TEXTURES = ("floor_tiles_bw", "asphalt", "wood", "concrete", "marble", "grass", "cardboard",
                  "ceiling_tiles")
OBSTACLES = ("barrel", "cone", "office_chair", "box")
DOOR_WIDTH = 1.2


@dataclasses.dataclass(frozen=True)
class Room:
    x0: float
    y0: float
    x1: float
    y1: float
    wall_tex: str
    floor_tex: str
    paintings: tuple[tuple[str, int, float], ...]  # (portrait index, wall 0..3 = E N W S, offset along wall)
    obstacle: tuple[str, float, float] | None  # (kind, x, y)

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])


@dataclasses.dataclass(frozen=True)
class Door:
    a: int
    b: int
    x0: float  # the free rectangle joining the two rooms
    y0: float
    x1: float
    y1: float


@dataclasses.dataclass(frozen=True)
class Layout:
    seed: int
    rows: int
    cols: int
    rooms: tuple[Room, ...]
    doors: tuple[Door, ...]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return (min(r.x0 for r in self.rooms), min(r.y0 for r in self.rooms),
                max(r.x1 for r in self.rooms), max(r.y1 for r in self.rooms))

    def free_rects(self) -> list[tuple[float, float, float, float]]:
        return [(r.x0, r.y0, r.x1, r.y1) for r in self.rooms] + [(d.x0, d.y0, d.x1, d.y1) for d in self.doors]

    def room_at(self, xy) -> int | None:
        for i, r in enumerate(self.rooms):
            if r.x0 <= xy[0] <= r.x1 and r.y0 <= xy[1] <= r.y1:
                return i
        return None


def make_layout(seed: int, rows: int = 2, cols: int = 3, room_size: float = 4.0, gap: float = 0.5,
                num_portraits: int = 82, loop_prob: float = 0.3) -> Layout:
    """A seeded floor of rows x cols rooms, `gap` m thick walls / short corridors between them."""
    rng = np.random.default_rng(seed)
    pitch = room_size + gap
    walls = rng.permutation(len(WALL_TEXTURES))
    floors = rng.permutation(len(FLOOR_TEXTURES))
    portraits = rng.permutation(num_portraits)
    rooms = []
    for i in range(rows):
        for j in range(cols):
            k = i * cols + j
            x0, y0 = j * pitch, i * pitch
            ox, oy = rng.choice([0.7, room_size - 0.7], 2)
            obstacle = (OBSTACLES[int(rng.integers(len(OBSTACLES)))], x0 + ox, y0 + oy) if rng.random() < 0.8 else None
            rooms.append(Room(x0, y0, x0 + room_size, y0 + room_size, WALL_TEXTURES[walls[k % len(walls)]],
                              FLOOR_TEXTURES[floors[k % len(floors)]], (), obstacle))
    # Spanning tree over the grid (randomised DFS), then extra doors for loops.
    edges = [(i * cols + j, i * cols + j + 1) for i in range(rows) for j in range(cols - 1)] + \
            [(i * cols + j, (i + 1) * cols + j) for i in range(rows - 1) for j in range(cols)]
    parent = list(range(rows * cols))

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a

    chosen = []
    for e in rng.permutation(len(edges)):
        a, b = edges[e]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            chosen.append((a, b))
        elif rng.random() < loop_prob:
            chosen.append((a, b))
    doors = []
    for a, b in sorted(chosen):
        ra, rb = rooms[a], rooms[b]
        c = float(rng.uniform(DOOR_WIDTH / 2 + 0.5, room_size - DOOR_WIDTH / 2 - 0.5))
        if b == a + 1:  # east-west neighbours: door spans y
            doors.append(Door(a, b, ra.x1, ra.y0 + c - DOOR_WIDTH / 2, rb.x0, ra.y0 + c + DOOR_WIDTH / 2))
        else:
            doors.append(Door(a, b, ra.x0 + c - DOOR_WIDTH / 2, ra.y1, ra.x0 + c + DOOR_WIDTH / 2, rb.y0))
    # Paintings (landmarks) on walls, never in a doorway.
    for k, r in enumerate(rooms):
        paintings = []
        while len(paintings) < 2:
            wall, off = int(rng.integers(4)), float(rng.uniform(0.8, room_size - 0.8))
            if not any(_door_on_wall(r, d, wall, off) for d in doors):
                paintings.append((int(portraits[(2 * k + len(paintings)) % num_portraits]), wall, off))
        rooms[k] = dataclasses.replace(r, paintings=tuple(paintings))
    return Layout(seed, rows, cols, tuple(rooms), tuple(doors))


def _door_on_wall(room: Room, door: Door, wall: int, offset: float, clearance: float = 0.6) -> bool:
    """Whether a painting at `offset` along wall 0..3 (E, N, W, S) would sit in or next to `door`."""
    if wall in (0, 2):  # east / west walls run along y
        x = room.x1 if wall == 0 else room.x0
        touches = door.x0 <= x <= door.x1 and door.y1 - door.y0 > door.x1 - door.x0
        lo, hi = door.y0 - room.y0, door.y1 - room.y0
    else:
        y = room.y1 if wall == 1 else room.y0
        touches = door.y0 <= y <= door.y1 and door.x1 - door.x0 > door.y1 - door.y0
        lo, hi = door.x0 - room.x0, door.x1 - room.x0
    return touches and lo - clearance < offset < hi + clearance


def occupancy(layout: Layout, resolution: float = 0.1, obstacle_radius: float = 0.45) -> tuple[np.ndarray, np.ndarray]:
    """Boolean free-space grid (H, W) and its origin (x, y) of cell (0, 0); row index grows with y.
    The grid has a blocked border, so distances to the outer walls are right."""
    bx0, by0, bx1, by1 = layout.bounds
    bx0, by0, bx1, by1 = bx0 - 0.5, by0 - 0.5, bx1 + 0.5, by1 + 0.5
    w, h = int(np.ceil((bx1 - bx0) / resolution)) + 1, int(np.ceil((by1 - by0) / resolution)) + 1
    free = np.zeros((h, w), bool)
    for x0, y0, x1, y1 in layout.free_rects():
        free[int(round((y0 - by0) / resolution)): int(round((y1 - by0) / resolution)) + 1,
             int(round((x0 - bx0) / resolution)): int(round((x1 - bx0) / resolution)) + 1] = True
    ys, xs = np.mgrid[0:h, 0:w]
    for r in layout.rooms:
        if r.obstacle:
            _, ox, oy = r.obstacle
            free &= np.hypot(xs * resolution + bx0 - ox, ys * resolution + by0 - oy) > obstacle_radius
    return free, np.array([bx0, by0])
