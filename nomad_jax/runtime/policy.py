"""`Policy`: NoMaD on a robot. Raw uint8 camera frames in; trajectories, waypoints and temporal distances
out, in metres in the robot frame (x forward, y left).

Context frames are kept `context_spacing_s` apart (default: the checkpoint's training spacing, 0.25 s for
4 Hz data) whatever the camera rate; the reference instead keeps the last 4 camera frames (~0.11 s apart
at 9 fps), a train/deploy mismatch (docs/runtime.md). Each tick encodes the frames once; the same context
serves the distance head and every sample. The model runs through `graphs`: JAX (compiled once
per input shape) or an ONNX export on ONNX Runtime.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from nomad_jax.actions import normalized_to_positions, to_metres
from nomad_jax.config import ModelConfig, Normalization
from nomad_jax.data.preprocess import crop_and_resize
from nomad_jax.deployment import DEPLOYMENTS, DeploymentConfig, resolve
from nomad_jax.hosts import has_jax
from nomad_jax.runtime.controller import MIN_WAYPOINT_M, NUM_SAMPLES, WAYPOINT_INDEX, choose_waypoint


def check_frame(frame) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        raise ValueError(f"camera frames must be uint8 RGB, got dtype {frame.dtype}")
    if frame.ndim != 3 or frame.shape[-1] != 3 or min(frame.shape[:2]) < 2:
        raise ValueError(f"camera frames must be (H, W, 3) RGB, got shape {frame.shape}")
    return frame


GOAL_CACHE = 256  # resized goal images a policy keeps: a map window's nodes and more (~7 MB at 96 px)


class ContextQueue:
    """The last frames, `spacing_s` apart: at each push, the frames nearest to t, t - s, ..., t - (T-1) s."""

    def __init__(self, num_frames: int, spacing_s: float, image_size: tuple[int, int]):
        self.num_frames, self.spacing, self.size = num_frames, spacing_s, tuple(image_size)
        self.buf: collections.deque = collections.deque()

    def reset(self) -> None:
        self.buf.clear()

    def push(self, frame: np.ndarray, t: float) -> None:
        if self.buf and t <= self.buf[-1][0]:
            raise ValueError(f"frame time {t} is not after the previous one ({self.buf[-1][0]})")
        self.buf.append((float(t), crop_and_resize(check_frame(frame), self.size)))
        horizon = (self.num_frames - 1) * self.spacing + self.spacing
        while len(self.buf) > 1 and self.buf[1][0] <= t - horizon:
            self.buf.popleft()

    @property
    def ready(self) -> bool:
        """Whether the oldest context frame is covered (else `frames` repeats the oldest frame held)."""
        return bool(self.buf) and self.buf[0][0] <= self.buf[-1][0] - (self.num_frames - 1) * self.spacing + 1e-6

    def entries(self) -> list[tuple[float, np.ndarray]]:
        """(capture time s, uint8 (H, W, 3)) of each context slot, oldest first."""
        return [self.buf[i] for i in self._picks()]

    def _picks(self) -> list[int]:
        """Buffer index of the frame nearest to each slot t - (T-1) s, ..., t."""
        if not self.buf:
            raise RuntimeError("empty context: push at least one camera frame first")
        times = np.array([t for t, _ in self.buf])
        return [int(np.argmin(np.abs(times - (times[-1] - k * self.spacing))))
                for k in range(self.num_frames - 1, -1, -1)]

    def frames(self) -> np.ndarray:
        """uint8 (T, H, W, 3), oldest first."""
        return np.stack([f for _, f in self.entries()])

    def times(self) -> np.ndarray:
        """Capture times (s) of the frames `frames` returns."""
        return np.array([t for t, _ in self.entries()])


def choose_sample(trajectories: np.ndarray) -> int:
    """The medoid of the K sampled trajectories (smallest summed distance to the others): the consensus
    mode, robust to a stray sample; the reference always takes sample 0, an arbitrary one."""
    flat = trajectories.reshape(len(trajectories), -1)
    d = np.linalg.norm(flat[:, None] - flat[None], axis=-1).sum(1)
    return int(np.argmin(d))


@dataclasses.dataclass
class PolicyOutput:
    trajectories: np.ndarray  # (K, L, 2) m, robot frame
    chosen: int
    waypoint: np.ndarray  # (2,) m: trajectories[chosen, waypoint_index], or a later one (choose_waypoint)
    distances: np.ndarray | None = None  # (M,) predicted temporal distances to the goal candidates
    subgoal: int | None = None  # index into the goal candidates


class Policy:
    """NoMaD policy over raw frames. `explore` (goal hidden) and `navigate` (goal candidates).

    `graphs` runs the model: `runtime.graphs.JaxGraphs` (a checkpoint, compiled with JAX) or
    `runtime.onnx_graphs.OnnxGraphs` (an ONNX export, on ONNX Runtime, no JAX needed); everything around
    them (context queue, noise, units, sample choice) is the same NumPy code for both.

    `deployment`: the settings it is driven with (`runtime.RobotLoop` reads them); its `guidance` and
    `resample_noise` are the sampler's unless given here, and `self.deployment` holds those in force.
    """

    def __init__(self, graphs, normalization: Normalization = Normalization(), *, num_samples: int | None = None,
                 waypoint_index: int = WAYPOINT_INDEX, min_waypoint_m: float = MIN_WAYPOINT_M,
                 context_spacing_s: float | None = None, seed: int = 0, resample_noise: bool | None = None,
                 guidance: float | None = None, deployment: DeploymentConfig = DEPLOYMENTS["reference"]):
        guidance = deployment.guidance if guidance is None else guidance
        resample_noise = deployment.resample_noise if resample_noise is None else resample_noise
        self.graphs, self.config, self.norm = graphs, graphs.config, normalization
        fixed = graphs.num_samples  # an ONNX export's K, or None: any
        num_samples = (fixed or NUM_SAMPLES) if num_samples is None else num_samples
        if not (isinstance(num_samples, int) and num_samples >= 1):
            raise ValueError(f"num_samples must be an integer >= 1, got {num_samples!r}")
        if fixed is not None and num_samples != fixed:
            raise ValueError(f"num_samples={num_samples}, but this export's sampler draws {fixed} samples "
                             f"(re-export with --num-samples {num_samples})")
        if not (isinstance(waypoint_index, int) and 0 <= waypoint_index < self.config.len_traj_pred):
            raise ValueError(f"waypoint_index must be in 0 ... {self.config.len_traj_pred - 1} (the model predicts "
                             f"{self.config.len_traj_pred} waypoints), got {waypoint_index!r}")
        if not (isinstance(min_waypoint_m, (int, float)) and np.isfinite(min_waypoint_m) and min_waypoint_m >= 0):
            raise ValueError(f"min_waypoint_m must be a finite number of metres >= 0, got {min_waypoint_m!r}")
        spacing = normalization.context_spacing_s if context_spacing_s is None else context_spacing_s
        if not (isinstance(spacing, (int, float)) and np.isfinite(spacing) and spacing > 0):
            raise ValueError(f"context_spacing_s must be a finite number of seconds > 0, got {spacing!r}")
        if not (isinstance(guidance, (int, float)) and np.isfinite(guidance) and guidance >= 0):
            raise ValueError(f"guidance must be a finite number >= 0 (1: none), got {guidance!r}")
        if guidance != 1 and not getattr(graphs, "guides", False):
            raise ValueError(f"guidance={guidance} needs the guided sampler of a checkpoint run on JAX; an "
                             "export's sampler has none (use guidance 1)")
        # Classifier-free guidance of goal-conditioned samples (`JaxGraphs.sample_guided`): 1 samples from
        # the goal-shown context alone (the reference); above 1 the goal's pull is amplified.
        self.guidance = float(guidance)
        self.k, self.waypoint_index, self.min_waypoint = num_samples, waypoint_index, float(min_waypoint_m)
        self.queue = ContextQueue(self.config.num_frames, spacing, self.config.image_size)
        self.n_steps = graphs.num_steps
        self.seed, self.rng, self._t = seed, np.random.default_rng(seed), 0.0
        # True: fresh diffusion noise every tick (the reference). False: one draw per episode (`reset`), so
        # from tick to tick the samples change only with what the robot sees and the chosen one does not
        # jump between modes (turn left / turn right) on the draw alone.
        self.resample_noise, self._held_noise = bool(resample_noise), None
        self.deployment = dataclasses.replace(deployment, guidance=self.guidance, resample_noise=self.resample_noise)
        # Observation tokens of the context's frames by capture time, when the graphs can run from them:
        # each camera frame is encoded once, not once per tick it stays in the context.
        self._tokens: dict[float, np.ndarray] = {}
        self._tokens_version = None
        # Goal images resized for the model, by content: a map's nodes come back every tick, and their
        # crop and resize (~0.3 ms each) was most of a navigation tick's host work.
        self._goal_images: collections.OrderedDict[tuple, np.ndarray] = collections.OrderedDict()

    @classmethod
    def from_variables(cls, config: ModelConfig, variables: dict, normalization: Normalization = Normalization(),
                       *, num_inference_steps: int | None = None, **kw) -> "Policy":
        from nomad_jax.runtime.graphs import JaxGraphs

        return cls(JaxGraphs(config, variables, num_inference_steps), normalization, **kw)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, num_inference_steps: int | None = None,
                        providers: list[str] | None = None, allow_failed_check: bool = False,
                        overrides: dict | None = None, **kw) -> "Policy":
        """A model directory (e.g. converted from nomad.pth), a training workdir (EMA weights), an export
        (`python -m nomad_jax.export`: ONNX runs on ONNX Runtime with `providers`, StableHLO on JAX), or a
        policy server's `ws://HOST:PORT` (`nomad_jax.serve`: the graphs run there, `runtime.remote`).
        An export whose check against JAX failed is refused unless `allow_failed_check`. The deployment
        is the one the checkpoint records unless `deployment=` is given, with the fields in `overrides`
        replaced (`deployment.resolve`'s keywords, e.g. `deployment.overrides(args)`)."""
        from nomad_jax.artifacts import EXPORT_JSON, checkpoint_kind, read_deployment, read_export
        from nomad_jax.runtime.remote import RemoteGraphs, is_server_url

        if is_server_url(path):  # a policy server's model (`nomad_jax.serve`): token from $NOMAD_SERVER_TOKEN
            if num_inference_steps is not None:
                raise ValueError("a policy server's graphs have their denoising steps; set them where it serves")
            graphs = RemoteGraphs(path)
            kw["deployment"] = resolve(kw.get("deployment", graphs.deployment), **(overrides or {}))
            return cls(graphs, graphs.normalization, **kw)
        kind = checkpoint_kind(path)
        if kind == "export":
            if num_inference_steps is not None:
                raise ValueError("an export has its number of denoising steps built in; re-export to change it")
            meta = read_export(path, allow_failed_check)
            if "stablehlo" in meta["graphs"] and not has_jax():
                raise ImportError(f"{path} is a StableHLO export, which runs on JAX; this install has no JAX: "
                                  f"export ONNX instead (python -m nomad_jax.export CHECKPOINT --format onnx --out DIR)")
            if "deployment" not in kw:  # from the export.json just read and checked
                kw["deployment"] = read_deployment(path, (meta, EXPORT_JSON))
            kw["deployment"] = resolve(kw["deployment"], **(overrides or {}))
            if "stablehlo" in meta["graphs"]:
                from nomad_jax.runtime.graphs import StableHLOGraphs

                graphs = StableHLOGraphs(path, meta)
            else:
                from nomad_jax.runtime.onnx_graphs import OnnxGraphs

                graphs = OnnxGraphs(path, providers, meta)
            return cls(graphs, Normalization.from_dict(meta["normalization"]), **kw)
        if not has_jax():
            what = "a model directory" if kind == "model" else "a training workdir"
            raise ImportError(f"{path} is {what}, which runs on JAX, and this install has none: export it where "
                              f"JAX is (python -m nomad_jax.export {path} --format onnx --out {path}-onnx) and "
                              "load the export")
        from nomad_jax.artifacts import load_deployable, load_model

        if "deployment" in kw:
            config, variables, norm = load_model(path)
        else:
            config, variables, norm, kw["deployment"] = load_deployable(path)
        kw["deployment"] = resolve(kw["deployment"], **(overrides or {}))
        return cls.from_variables(config, variables, norm, num_inference_steps=num_inference_steps, **kw)

    # -- context ----------------------------------------------------------------------------------
    def reset(self, episode: int | None = None) -> None:
        """A new episode: the context emptied. `episode`: its seed; the noise then comes from (`seed`,
        `episode`), so an episode's draws do not depend on how many ticks the episodes before it took."""
        if episode is not None:
            self.rng = np.random.default_rng([self.seed, episode])
        self.queue.reset()
        self._t = 0.0
        self._held_noise = None
        self._tokens.clear()

    @property
    def metres_per_unit(self) -> float:
        """The scale its trajectories are deployed at: metres per dataset unit (the training data's)."""
        return self.norm.metric_waypoint_spacing * self.norm.waypoint_spacing

    @property
    def time(self) -> float:
        """Capture time (s) of the latest frame observed."""
        return self._t

    def observe(self, frame: np.ndarray, t: float | None = None) -> None:
        """Adds a camera frame taken at time t (s); without t, frames are taken to come one context
        spacing apart (the checkpoint's, 0.25 s for 4 Hz data)."""
        if t is not None and (isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, float, np.integer, np.floating))
                              or not np.isfinite(t)):
            raise ValueError(f"frame time t must be a finite number of seconds (e.g. a header stamp's sec + "
                             f"nanosec * 1e-9), got {t!r} ({type(t).__name__})")
        t = self._t + self.queue.spacing if t is None else float(t)
        self.queue.push(frame, t)
        self._t = t

    def _obs(self) -> np.ndarray:
        return self.queue.frames()[None]

    def _context_tokens(self) -> np.ndarray | None:
        """(1, T, D) tokens of the context frames, encoding only the frames not seen before; None where
        the graphs run from frames only (ONNX, StableHLO)."""
        if not getattr(self.graphs, "caches_frames", False):
            return None
        if self._tokens_version != self.graphs.weights_version:
            self._tokens, self._tokens_version = {}, self.graphs.weights_version
        entries = self.queue.entries()
        for t, frame in entries:
            if t not in self._tokens:  # one frame per call: one compiled shape, the steady-state tick's
                self._tokens[t] = self.graphs.frame_tokens(frame[None])[0]
        self._tokens = {t: self._tokens[t] for t, _ in entries}
        return np.stack([self._tokens[t] for t, _ in entries])[None]

    def _goal_image(self, frame) -> np.ndarray:
        """The model's input for one goal frame, kept for the last `GOAL_CACHE` distinct frames (keyed by a
        digest of their pixels, so a frame changed in place is resized again)."""
        frame = np.ascontiguousarray(check_frame(frame))
        key = (frame.shape, hashlib.blake2b(frame.data, digest_size=16).digest())
        image = self._goal_images.get(key)
        if image is None:
            image = self._goal_images[key] = crop_and_resize(frame, self.config.image_size)
            if len(self._goal_images) > GOAL_CACHE:
                self._goal_images.popitem(last=False)
        else:
            self._goal_images.move_to_end(key)
        return image

    def _noise(self):
        if not self.resample_noise and self._held_noise is not None:
            return self._held_noise
        shape = (self.k, self.config.len_traj_pred, self.config.action_dim)
        noise = (self.rng.standard_normal(shape).astype(np.float32),
                 self.rng.standard_normal((self.n_steps,) + shape).astype(np.float32))
        self._held_noise = None if self.resample_noise else noise
        return noise

    def _output(self, normalized, **extra) -> PolicyOutput:
        pos = normalized_to_positions(np.asarray(normalized, np.float64), self.config.action_stats)
        traj = to_metres(pos, self.norm.metric_waypoint_spacing, self.norm.waypoint_spacing).astype(np.float32)
        i = choose_sample(traj)
        return PolicyOutput(traj, i, choose_waypoint(traj[i], self.waypoint_index, self.min_waypoint), **extra)

    # -- modes --------------------------------------------------------------------------------------
    def explore(self, frame: np.ndarray | None = None, t: float | None = None) -> PolicyOutput:
        """Undirected mode (goal hidden): K sampled trajectories and the chosen waypoint, in metres."""
        if frame is not None:
            self.observe(frame, t)
        tokens = self._context_tokens()
        if tokens is None:
            return self._output(self.graphs.explore(self._obs(), *self._noise()))
        return self._output(self.graphs.explore_tokens(tokens, *self._noise()))

    def distances(self, goal_frames, pad_to: int | None = None) -> tuple[object, np.ndarray]:
        """Contexts (M, D) and predicted temporal distances (M,) from the current context to each goal.

        `pad_to`: encode that many candidates, repeating the last, so a caller whose candidate count
        varies tick to tick (a map window, an exploration neighbourhood) runs one compiled shape; the
        distances returned are the real candidates' only (contexts keep the padded rows)."""
        if isinstance(goal_frames, np.ndarray) and goal_frames.ndim == 3:
            raise ValueError("goal_frames is one image; pass a list of (H, W, 3) frames, e.g. [frame]")
        goals = [self._goal_image(g) for g in goal_frames]
        if not goals:
            raise ValueError("navigate needs at least one goal image")
        m = len(goals)
        goals += [goals[-1]] * max(0, (pad_to or 0) - m)
        shown = np.zeros((len(goals),), bool)
        tokens = self._context_tokens()
        if tokens is None:
            c, d = self.graphs.encode(self._obs(), np.stack(goals), shown)
        else:
            c, d = self.graphs.encode_tokens(tokens, self.queue.entries()[-1][1][None], np.stack(goals), shown)
        return c, d[:m]

    def navigate(self, goal_frames, frame: np.ndarray | None = None, t: float | None = None,
                 subgoal: int | None = None, close_threshold: float = 3.0) -> PolicyOutput:
        """Goal-conditioned mode: distances to the candidates, then trajectories toward the subgoal
        (given, or the closest candidate, or the next one once within `close_threshold` steps)."""
        from nomad_jax.runtime.topomap import subgoal as pick

        if frame is not None:
            self.observe(frame, t)
        c, d = self.distances(goal_frames)
        return self.toward(c, d, pick(d, 0, close_threshold) if subgoal is None else int(subgoal))

    def navigate_map(self, navigator, images) -> tuple[PolicyOutput, bool]:
        """One tick along a topological map (simulator, ROS node and exploration routes alike): localise
        in the window, pick the subgoal, sample toward it. Returns (output, reached the goal node)."""
        from nomad_jax.runtime.topomap import window_distances

        start = navigator.nodes().start
        c, _, d = window_distances(self, navigator, images)
        _, sg, reached = navigator.update(d)
        return self.toward(c, d, sg - start), reached

    def toward(self, contexts, distances: np.ndarray, subgoal: int) -> PolicyOutput:
        """Trajectories toward candidate `subgoal`, from contexts already computed by `distances`
        (so a tick that localises first encodes its frames once)."""
        if not 0 <= subgoal < len(distances):
            raise ValueError(f"subgoal {subgoal} is not one of the {len(distances)} goal candidates (0 ... "
                             f"{len(distances) - 1})")
        shown = contexts[subgoal:subgoal + 1]
        if self.guidance == 1:
            out = self.graphs.sample(shown, *self._noise())
        else:  # the goal-hidden context of the same frames (their tokens are kept: no encoder pass)
            hidden = self.graphs.undirected_context(self._context_tokens())
            out = self.graphs.sample_guided(shown, hidden, self.guidance, *self._noise())
        return self._output(out, distances=distances, subgoal=subgoal)
