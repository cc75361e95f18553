"""A MiniWorld world built from a `Layout`, and the differential-drive robot that lives in it.

Robot: radius 0.2 m; a forward camera (`nomad_jax.camera.CAMERA`); unicycle (v, omega) control held for
one control period (`dt`, the `sim` robot profile's) and integrated in 5 sub-steps; a sub-step that would intersect a wall or an object is
rejected (the robot stops there) and each new contact counts as one collision. Odometry is exact.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os

import numpy as np

from nomad_jax.camera import CAMERA
from nomad_jax.deployment import PROFILES
from nomad_jax.sim.layout import Layout

ROBOT_RADIUS = 0.2
SUBSTEPS = 5


def _headless():
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyglet

    pyglet.options["headless"] = True
    return pyglet


@contextlib.contextmanager
def _fast_texture_loading(pyglet):
    """Decode textures with PIL: stock pyglet converts pixels with a pure-Python regex (~0.3 s each)."""
    from PIL import Image

    original = pyglet.image.load

    def load(path, *a, **kw):
        with Image.open(path) as im:
            im = im.convert("RGBA")
            w, h = im.size
            return pyglet.image.ImageData(w, h, "RGBA", im.tobytes(), pitch=-w * 4)

    pyglet.image.load = load
    try:
        yield
    finally:
        pyglet.image.load = original


@contextlib.contextmanager
def _drop_lines(prefix: str):
    """Drops stdout lines that start with `prefix` (a library's unconditional print); the rest pass."""
    import io
    import sys

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        try:
            yield
        finally:
            kept = [line for line in buf.getvalue().splitlines(True) if not line.startswith(prefix)]
            sys.stdout.write("".join(kept))


def _env_class():
    pyglet = _headless()
    with _fast_texture_loading(pyglet):
        import miniworld  # noqa: F401
    from miniworld.entity import Box, ImageFrame, MeshEnt
    from miniworld.miniworld import MiniWorldEnv
    from miniworld.opengl import Texture

    portraits_dir = os.path.join(os.path.dirname(miniworld.__file__), "textures", "portraits")
    portraits = sorted(f[:-4] for f in os.listdir(portraits_dir) if f.endswith(".png"))
    for p in portraits:
        Texture.tex_paths.setdefault(f"portraits/{p}", [os.path.join(portraits_dir, p + ".png")])

    class LayoutEnv(MiniWorldEnv):
        def __init__(self, layout: Layout, width: int, height: int):
            self.layout = layout
            # MiniWorld asks for 8x / 16x multisampled frame buffers and prints a line for every buffer
            # when the driver offers fewer (Mesa's llvmpipe: 4); the fallback is fine, the line is noise.
            with _drop_lines("Falling back to num_samples="):
                super().__init__(max_episode_steps=10**9, obs_width=width, obs_height=height,
                                 window_width=width, window_height=height, domain_rand=False)

        def _gen_world(self):
            made = []
            for r in self.layout.rooms:
                made.append(self.add_rect_room(r.x0, r.x1, -r.y1, -r.y0, wall_tex=r.wall_tex,
                                               floor_tex=r.floor_tex, ceil_tex="ceiling_tile_noborder"))
            for d in self.layout.doors:
                if d.b == d.a + 1:
                    self.connect_rooms(made[d.a], made[d.b], min_z=-d.y1, max_z=-d.y0)
                else:
                    self.connect_rooms(made[d.a], made[d.b], min_x=d.x0, max_x=d.x1)
            for r in self.layout.rooms:
                for idx, wall, off in r.paintings:
                    pos, yaw = _wall_point(r, wall, off)
                    self.entities.append(ImageFrame(np.array([pos[0], 1.0, -pos[1]]), yaw,
                                                    f"portraits/{portraits[idx % len(portraits)]}", 0.9))
                if r.obstacle:
                    kind, ox, oy = r.obstacle
                    ent = Box(color="red", size=0.5) if kind == "box" else MeshEnt(kind, height=0.8)
                    self.place_entity(ent, pos=np.array([ox, 0, -oy]), dir=0)
            self.place_agent(pos=np.array([*self.layout.rooms[0].center[:1], 0, -self.layout.rooms[0].center[1]]),
                             dir=0)

    return LayoutEnv, pyglet


def _wall_point(room, wall: int, offset: float) -> tuple[np.ndarray, float]:
    """A point on wall 0..3 (E, N, W, S) of a room and the MiniWorld dir facing into the room."""
    x0, y0, x1, y1 = room.x0, room.y0, room.x1, room.y1
    eps = 0.06
    if wall == 0:
        return np.array([x1 - eps, y0 + offset]), math.pi  # faces west
    if wall == 1:
        return np.array([x0 + offset, y1 - eps]), -math.pi / 2  # faces south
    if wall == 2:
        return np.array([x0 + eps, y0 + offset]), 0.0
    return np.array([x0 + offset, y0 + eps]), math.pi / 2


@dataclasses.dataclass
class Pose:
    x: float
    y: float
    yaw: float

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])


def advance(pose: Pose, v: float, omega: float, h: float) -> Pose:
    """One integration sub-step of the unicycle (h s): turn by omega * h, then move v * h along the new
    heading. Walls are the caller's (`World.step`)."""
    yaw = pose.yaw + omega * h
    return Pose(pose.x + v * h * math.cos(yaw), pose.y + v * h * math.sin(yaw), yaw)


class World:
    """One simulated floor with a robot. Frames are uint8 (H, W, 3); poses in the world frame."""

    def __init__(self, layout: Layout, image_size: tuple[int, int] = CAMERA.image_size,
                 dt: float = PROFILES["sim"].dt):
        env_cls, pyglet = _env_class()
        with _fast_texture_loading(pyglet):
            self.env = env_cls(layout, width=image_size[1], height=image_size[0])
            self.env.reset(seed=layout.seed)
        a = self.env.agent
        a.radius, a.cam_height, a.cam_fov_y = ROBOT_RADIUS, CAMERA.height_m, CAMERA.fov_y_deg
        self.layout, self.dt = layout, dt
        self.collisions, self._in_contact = 0, False
        self.path_length = 0.0

    # -- state ------------------------------------------------------------------------------------
    @property
    def pose(self) -> Pose:
        p = self.env.agent.pos
        return Pose(float(p[0]), float(-p[2]), float(self.env.agent.dir))

    def set_pose(self, pose: Pose) -> None:
        self.env.agent.pos = np.array([pose.x, 0.0, -pose.y])
        self.env.agent.dir = float(pose.yaw)
        self._in_contact = False

    def snapshot(self) -> tuple:
        """Pose and counters, for `restore`: a side trip (an expert branching off a policy's drive)
        leaves no trace in the main drive's pose, collisions or path length."""
        return self.pose, self.collisions, self._in_contact, self.path_length

    def restore(self, snapshot: tuple) -> None:
        pose, self.collisions, in_contact, self.path_length = snapshot
        self.set_pose(pose)
        self._in_contact = in_contact

    def reset_counters(self) -> None:
        self.collisions, self._in_contact, self.path_length = 0, False, 0.0

    def is_free(self, xy) -> bool:
        return not self.env.intersect(self.env.agent, np.array([xy[0], 0.0, -xy[1]]), ROBOT_RADIUS)

    # -- acting and seeing -----------------------------------------------------------------------
    def step(self, v: float, omega: float) -> bool:
        """Applies (v m/s, omega rad/s) for one control period. Returns True if the robot hit something."""
        h = self.dt / SUBSTEPS
        pose, hit = self.pose, False
        for _ in range(SUBSTEPS):
            nxt = advance(pose, v, omega, h)
            if v != 0 and not self.is_free(nxt.xy):
                # a disc turns freely in contact (MiniWorld never blocks a turn): only the move is refused
                hit = True
                nxt = Pose(pose.x, pose.y, nxt.yaw)
            else:
                self.path_length += abs(v) * h
            pose = nxt
        if hit and not self._in_contact:
            self.collisions += 1
        self._in_contact = hit
        self.env.agent.pos = np.array([pose.x, 0.0, -pose.y])
        self.env.agent.dir = (pose.yaw + math.pi) % (2 * math.pi) - math.pi
        return hit

    def render(self) -> np.ndarray:
        return np.ascontiguousarray(self.env.render_obs())

    def render_at(self, pose: Pose) -> np.ndarray:
        """The camera image at another pose (goal images, topological map nodes)."""
        saved = self.pose
        self.set_pose(pose)
        img = self.render()
        self.set_pose(saved)
        return img

    def close(self) -> None:
        self.env.close()
