"""Writes tests/golden/train_parity.npz: 20 iterations of the official `train_nomad` loop body
(visualnav-transformer train_utils.py, spec section 5) on one fixed batch, for tests/test_train_parity.py.

    ~/.cache/nomad-refbench/venv/bin/python tests/golden/make_train_parity.py   # the refbench venv (torch)

From the reference's own initial weights (../shared/reference/nomad_random.pth), with everything random
drawn here and saved so that the project's side replays it: the goal masks, the diffusion noise and the
timesteps. Dropout, attention dropout and drop-connect are off on both sides (their masks cannot be
replayed across frameworks). The loss is the reference's as written, its distance-loss reduction
included; AdamW(lr 1e-4) as train.py builds it; the EMA is diffusers 0.11.1's rule (spec: decay 0 for
updates 0 and 1, then 1 - n^-0.75), written out because the refbench venv has a later diffusers whose
EMAModel counts one step differently.

Saved: per-step `loss`, `dist_loss`, `diffusion_loss`; the inputs; and for every parameter tensor, in
PyTorch layout, its values at up to 32 evenly spaced flat indices after the 20 steps (`final`) and in the
EMA (`ema`), plus the norm of its whole change (`delta_norm`). A dev tool: the library never imports torch.
"""

from __future__ import annotations

import argparse
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
REFBENCH = os.environ.get("NOMAD_REFBENCH_DIR", os.path.join(REPO, "..", "shared", "refbench"))
sys.path.insert(0, REFBENCH)

import numpy as np  # noqa: E402
import ref_bench as rb  # noqa: E402  (puts the reference sources on sys.path)
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

STEPS, BATCH, LR, SAMPLES_PER_TENSOR = 20, 8, 1e-4, 32
ACTION_MASK = np.array([1, 1, 1, 0, 1, 1, 0, 1], np.float32)


def sample_index(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, SAMPLES_PER_TENSOR)).astype(np.int32))


def inputs(cfg: dict, rng: np.random.Generator) -> dict[str, np.ndarray]:
    h, w = cfg["image_size"][1], cfg["image_size"][0]
    frames = cfg["context_size"] + 1
    actions = np.cumsum(rng.uniform(-0.5, 1.5, (BATCH, cfg["len_traj_pred"], 2)), axis=1)
    deltas = rb.normalize_data(rb.get_delta(actions), rb.load_action_stats()).astype(np.float32)
    goal_mask = rng.uniform(size=(STEPS, BATCH)) < float(cfg["goal_mask_prob"])
    goal_mask[:, 0] = False  # every step has a goal-shown sample ...
    goal_mask[:, 1] = True  # ... and a goal-hidden one
    blocky = lambda *shape: np.repeat(np.repeat(rng.integers(0, 256, shape, dtype=np.uint8), 4, -3), 4, -2)  # noqa: E731
    return {  # images in 4x4 blocks: the same content at a 16th of the file size
        "obs": blocky(BATCH, frames, h // 4, w // 4, 3),
        "goal": blocky(BATCH, h // 4, w // 4, 3),
        "normalized_deltas": deltas,
        "distance": rng.integers(0, 21, (BATCH,)).astype(np.int32),
        "action_mask": ACTION_MASK.astype(bool),
        "goal_mask": goal_mask,
        "noise": rng.standard_normal((STEPS, BATCH, cfg["len_traj_pred"], 2)).astype(np.float32),
        "timesteps": rng.integers(0, cfg["num_diffusion_iters"], (STEPS, BATCH)).astype(np.int32),
    }


def no_dropout(model: nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, nn.Dropout):
            m.p = 0.0
        if isinstance(m, nn.MultiheadAttention):
            m.dropout = 0.0
    # efficientnet_pytorch reads the drop-connect rate only from its private global params
    for enc in (model.vision_encoder.obs_encoder, model.vision_encoder.goal_encoder):
        enc._global_params = enc._global_params._replace(drop_connect_rate=None)  # noqa: SLF001


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(HERE, "train_parity.npz"))
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = rb.load_config()
    model, sched = rb.build_model(cfg)
    model.load_state_dict(torch.load(os.path.join(rb.FIXTURES, "nomad_random.pth"), map_location="cpu"), strict=True)
    no_dropout(model)
    model.train()
    x = inputs(cfg, np.random.default_rng(0))
    norm = lambda img: (img - torch.tensor(rb.IMAGENET_MEAN)[:, None, None]) / torch.tensor(rb.IMAGENET_STD)[:, None, None]  # noqa: E731
    obs = torch.from_numpy(x["obs"]).float().div(255).permute(0, 1, 4, 2, 3)  # (B, T, 3, H, W)
    obs_img = torch.cat([norm(obs[:, i]) for i in range(obs.shape[1])], dim=1)  # frames on channels, oldest first
    goal_img = norm(torch.from_numpy(x["goal"]).float().div(255).permute(0, 3, 1, 2))
    naction, distance = torch.from_numpy(x["normalized_deltas"]), torch.from_numpy(x["distance"]).float()
    action_mask = torch.from_numpy(ACTION_MASK)
    alpha = float(cfg["alpha"])
    optimizer = torch.optim.AdamW(model.parameters(), lr=LR)
    params = dict(model.named_parameters())
    ema = {k: p.detach().clone() for k, p in params.items()}
    init = {k: p.detach().clone() for k, p in params.items()}
    rec = {"loss": [], "dist_loss": [], "diffusion_loss": []}
    for n in range(STEPS):
        goal_mask = torch.from_numpy(x["goal_mask"][n]).long()
        cond = model("vision_encoder", obs_img=obs_img, goal_img=goal_img, input_goal_mask=goal_mask)
        dist_pred = model("dist_pred_net", obsgoal_cond=cond)
        dist_loss = F.mse_loss(dist_pred.squeeze(-1), distance)
        dist_loss = (dist_loss * (1 - goal_mask.float())).mean() / (1e-2 + (1 - goal_mask.float()).mean())
        noise, t = torch.from_numpy(x["noise"][n]), torch.from_numpy(x["timesteps"][n]).long()
        noise_pred = model("noise_pred_net", sample=sched.add_noise(naction, noise, t), timestep=t, global_cond=cond)
        per_sample = F.mse_loss(noise_pred, noise, reduction="none").mean(dim=(1, 2))
        diffusion_loss = (per_sample * action_mask).mean() / (action_mask.mean() + 1e-2)
        loss = alpha * dist_loss + (1 - alpha) * diffusion_loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        decay = 0.0 if n <= 1 else min(0.9999, 1.0 - n ** -0.75)
        with torch.no_grad():
            for k, p in params.items():
                ema[k].mul_(decay).add_(p.detach(), alpha=1.0 - decay)
        for name, v in (("loss", loss), ("dist_loss", dist_loss), ("diffusion_loss", diffusion_loss)):
            rec[name].append(float(v))
        print(f"step {n}: loss {float(loss):.6f}", file=sys.stderr)
    out = {k: np.asarray(v, np.float64) for k, v in rec.items()} | {f"input/{k}": v for k, v in x.items()}
    for k, p in params.items():
        final = p.detach().numpy().reshape(-1)
        idx = sample_index(final.size)
        out[f"param/{k}/index"] = idx
        out[f"param/{k}/final"] = final[idx]
        out[f"param/{k}/ema"] = ema[k].numpy().reshape(-1)[idx]
        out[f"param/{k}/delta_norm"] = np.float64(np.linalg.norm(final - init[k].numpy().reshape(-1)))
    np.savez_compressed(a.out, **out)
    print(f"wrote {a.out}: {len(params)} tensors, final loss {rec['loss'][-1]:.6f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
