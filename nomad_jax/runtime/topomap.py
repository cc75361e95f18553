"""Topological-map navigation logic (the paper's graph; the reference `navigate.py`, NoMaD branch).

Pure functions over predicted temporal distances, so they are tested on constructed sequences:
  window(closest, radius, goal)     -> nodes [start, end] (inclusive) to compare against
  localize(dists, start)            -> closest node index in the *map* (start + argmin: the window offset
                                       is the classic off-by-one to get right)
  subgoal(dists, start, threshold, ahead)
                                    -> the node to head for: the closest, or the one `ahead` nodes after it
                                       once within `threshold` predicted steps of it (the reference: 1;
                                       threshold None: always)
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np

from nomad_jax.paths import not_regular, read_regular


def load_map(directory: str | Path) -> list[np.ndarray]:
    """A topological map directory: 0.png ... N-1.png (or .jpg), node order by the number, goal last.
    Written by `python -m nomad_jax.data.topomap` from a recorded episode, or by hand from images.

    Every node must be a readable image file inside the directory: a symbolic link is followed only to a
    file within it (a map is copied to a robot as one directory), and a broken, truncated or non-image
    node is refused naming it."""
    root = Path(directory)
    if not root.is_dir():
        what = "no such directory" if not root.exists() else "a file, not a directory"
        raise ValueError(f"{directory}: {what}; a topological map is a directory of images 0.png ... N-1.png")
    files = [p for p in root.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg")]
    odd = sorted(p.name for p in files if not (p.stem.isascii() and p.stem.isdigit()) or p.stem != str(int(p.stem)))
    if not files or odd:
        raise ValueError(f"{directory}: a topological map is images named 0.png ... N-1.png (without zero padding)"
                         + (f"; {odd[0]} is not such a name" if odd else ": it has none"))
    numbers = sorted(int(p.stem) for p in files)
    twice = sorted({n for n in numbers if numbers.count(n) > 1})
    if twice:
        raise ValueError(f"{directory}: node {twice[0]} is there twice ({', '.join(p.name for p in files if int(p.stem) == twice[0])})")
    files.sort(key=lambda p: int(p.stem))
    if numbers != list(range(len(files))):
        gaps = sorted(set(range(numbers[-1] + 1)) - set(numbers))
        raise ValueError(f"{directory}: node numbers must run 0 ... {len(files) - 1} without gaps (missing "
                         f"{', '.join(map(str, gaps[:5]))})")
    inside = root.resolve()
    images = []
    for p in files:
        kind = not_regular(p)
        if kind is not None:
            raise ValueError(f"{p}: not an image file ({kind})")
        target = p.resolve()
        if p.is_symlink() and inside not in target.parents:
            raise ValueError(f"{p}: a link out of the map directory (to {target}); copy the image in instead")
        images.append(read_image(p))
    return images


def read_image(path: str | Path, what: str | None = None) -> np.ndarray:
    """An image file (a map node, a goal image) -> uint8 (H, W, 3) RGB; anything else (missing, a broken
    link, a directory, a FIFO or device, not an image, a header claiming more than `MAX_IMAGE_PIXELS`) is
    refused in one line naming it (and the flag `what`)."""
    from PIL import Image, UnidentifiedImageError

    name = f"{what} {path}" if what else str(path)
    kind = not_regular(path)
    if kind is not None:
        raise ValueError(f"{name}: not an image file ({kind})")
    try:
        data = read_regular(path)
    except ValueError as e:
        raise ValueError(f"{what + ' ' if what else ''}{e}") from None
    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.width * im.height > MAX_IMAGE_PIXELS:
                raise ValueError(f"{name}: its header says {im.width}x{im.height} pixels, more than the "
                                 f"{MAX_IMAGE_PIXELS} an image of a map or goal may have")
            return np.asarray(im.convert("RGB"))
    except Image.DecompressionBombError:
        raise ValueError(f"{name}: its header says more than {MAX_IMAGE_PIXELS} pixels, over what an image of a "
                         "map or goal may have") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise ValueError(f"{name}: not a readable image ({type(e).__name__}: {e})") from None


MAX_IMAGE_PIXELS = 64_000_000  # 8K video is 33 M


def window(closest: int, radius: int, goal: int) -> tuple[int, int]:
    """Inclusive node range around the last localisation: [max(c - r, 0), min(c + r + 1, goal)]."""
    return max(closest - radius, 0), min(closest + radius + 1, goal)


def localize(dists: np.ndarray, start: int) -> int:
    """Map index of the node with the smallest predicted distance (dists[i] belongs to node start + i)."""
    return start + int(np.argmin(dists))


def subgoal(dists: np.ndarray, start: int, threshold: float | None, ahead: int = 1) -> int:
    """Map index of the subgoal: the closest node, or the one `ahead` nodes after it (at most the last
    candidate) when the closest is within `threshold` (None: always that one)."""
    i = int(np.argmin(dists))
    if threshold is None or dists[i] < threshold:
        i = min(i + ahead, len(dists) - 1)
    return start + i


def window_distances(policy, navigator: "TopoNavigator", images, extra=()) -> tuple[object, np.ndarray, np.ndarray]:
    """Contexts, and the distances `policy.distances` predicts from the current context to the `extra`
    frames (e.g. an exploration goal) and to the navigator's current window of map `images`, encoded at
    one shape for a whole route: len(extra) + navigator.max_nodes candidates. Returns (contexts, extra
    distances, window distances); the contexts' rows are extra first, then the window."""
    extra = list(extra)
    c, d = policy.distances(extra + [images[i] for i in navigator.nodes()], pad_to=len(extra) + navigator.max_nodes)
    return c, d[:len(extra)], d[len(extra):]


@dataclasses.dataclass
class TopoNavigator:
    """The localisation state over ticks: `nodes()` is the window of map nodes to compare the current
    observation against, `update(dists)` takes the predicted distances to them and returns (closest,
    subgoal, reached_goal). `Policy.navigate_map` runs one tick; every window fits in `max_nodes`, so one
    compiled encoder shape serves a whole route."""

    num_nodes: int
    radius: int = 4
    close_threshold: float | None = 3.0  # None: always head `ahead` nodes past the closest
    goal: int | None = None
    closest: int = 0
    ahead: int = 1  # nodes past the closest to head for once it is reached (the reference's 1)

    def __post_init__(self):
        if self.num_nodes < 1:
            raise ValueError("a topological map needs at least one node")
        if not 1 <= self.ahead <= self.radius + 1:
            raise ValueError(f"subgoal ahead must be in 1 ... radius + 1 = {self.radius + 1} (the window's "
                             f"last node), got {self.ahead}")
        if self.goal is None:
            self.goal = self.num_nodes - 1
        elif not (isinstance(self.goal, (int, np.integer)) and 0 <= self.goal < self.num_nodes):
            raise ValueError(f"goal node {self.goal!r} is not a node of this {self.num_nodes}-node map "
                             f"(0 ... {self.num_nodes - 1}; None: the last)")

    @property
    def max_nodes(self) -> int:
        """The largest window `nodes()` can return: 2 * radius + 2 nodes, or the whole map if smaller."""
        return min(2 * self.radius + 2, self.goal + 1)

    @property
    def at_goal(self) -> bool:
        """Localised at the goal node (the reference's `reached_goal`)."""
        return self.closest == self.goal

    @property
    def ahead_of_closest(self) -> int:
        """Index within `nodes()` of the node `ahead` past the closest (the goal at the route's end)."""
        return min(self.closest + self.ahead, self.goal) - self.nodes().start

    def nodes(self) -> range:
        start, end = window(self.closest, self.radius, self.goal)
        return range(start, end + 1)

    def update(self, dists: np.ndarray) -> tuple[int, int, bool]:
        """dists: predicted distances to `self.nodes()`, in order. Returns (closest, subgoal, reached)."""
        nodes = self.nodes()
        dists = np.asarray(dists, np.float64).reshape(-1)
        if len(dists) != len(nodes):
            raise ValueError(f"expected {len(nodes)} distances (nodes {nodes.start}..{nodes.stop - 1}), got {len(dists)}")
        self.closest = localize(dists, nodes.start)
        sg = subgoal(dists, nodes.start, self.close_threshold, self.ahead)
        return self.closest, sg, self.at_goal
