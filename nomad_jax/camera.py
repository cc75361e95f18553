"""The simulator robot's camera, one definition for the renderer (`sim.world`), everything that records
or reads frames at its size, and the dataset registry, which refuses simulator data another camera
rendered (every generated dataset records `CAMERA.record()`)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Camera:
    height_m: float  # above the floor
    fov_y_deg: float  # vertical field of view
    image_size: tuple[int, int]  # (H, W) pixels

    def record(self) -> dict:
        """What a generated dataset records of the camera that rendered it (its nomad_conversion.json)."""
        return {"height_m": self.height_m, "fov_y_deg": self.fov_y_deg}


# 100 deg vertical (about 115 deg horizontal at 4:3): the wide-angle view of the robots NoMaD's data comes
# from, so a subgoal a turn away is still in view.
CAMERA = Camera(height_m=0.5, fov_y_deg=100.0, image_size=(120, 160))
