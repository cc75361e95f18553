"""Top-down map pictures of a floor with trajectories, graph nodes and goals drawn over it (OpenCV)."""

from __future__ import annotations

import cv2
import numpy as np

from nomad_jax.sim.layout import Layout

PX = 40  # pixels per metre


class TopDown:
    def __init__(self, layout: Layout, margin: float = 0.5):
        x0, y0, x1, y1 = layout.bounds
        self.x0, self.y1, self.margin = x0 - margin, y1 + margin, margin
        w, h = int((x1 - x0 + 2 * margin) * PX), int((y1 - y0 + 2 * margin) * PX)
        self.base = np.full((h, w, 3), 40, np.uint8)
        for i, (rx0, ry0, rx1, ry1) in enumerate(layout.free_rects()):
            colour = (235, 235, 235) if i < len(layout.rooms) else (210, 225, 235)
            cv2.rectangle(self.base, self.px((rx0, ry1)), self.px((rx1, ry0)), colour, -1)
        for r in layout.rooms:
            if r.obstacle:
                cv2.circle(self.base, self.px(r.obstacle[1:]), int(0.3 * PX), (90, 90, 160), -1)
        self.image = self.base.copy()

    def px(self, xy) -> tuple[int, int]:
        return int(round((xy[0] - self.x0) * PX)), int(round((self.y1 - xy[1]) * PX))

    def path(self, points, colour=(200, 60, 30), thickness=2) -> "TopDown":
        pts = np.array([self.px(p) for p in points], np.int32)
        if len(pts) > 1:
            cv2.polylines(self.image, [pts], False, colour, thickness, cv2.LINE_AA)
        return self

    def nodes(self, points, colour=(40, 140, 40), radius=4) -> "TopDown":
        for p in points:
            cv2.circle(self.image, self.px(p), radius, colour, -1, cv2.LINE_AA)
        return self

    def links(self, pairs, colour=(120, 170, 230)) -> "TopDown":
        """Thin lines from each robot position to the map node it localised to that tick."""
        for a, b in pairs:
            cv2.line(self.image, self.px(a), self.px(b), colour, 1)
        return self

    def crosses(self, points, colour=(220, 0, 0), size=6) -> "TopDown":
        """An X where each collision began."""
        for p in points:
            x, y = self.px(p)
            cv2.line(self.image, (x - size, y - size), (x + size, y + size), colour, 2)
            cv2.line(self.image, (x - size, y + size), (x + size, y - size), colour, 2)
        return self

    def marker(self, xy, colour, label: str = "", radius=7) -> "TopDown":
        cv2.circle(self.image, self.px(xy), radius, colour, 2, cv2.LINE_AA)
        if label:
            cv2.putText(self.image, label, (self.px(xy)[0] + 8, self.px(xy)[1] - 8), cv2.FONT_HERSHEY_SIMPLEX,
                        0.45, colour, 1, cv2.LINE_AA)
        return self

    def save(self, path) -> None:
        cv2.imwrite(str(path), self.image[:, :, ::-1])
