"""python -m nomad_jax.eval --checkpoint DIR [--data NAME|PATH ...] [--split test] [--num-batches N]
                           [--batch-size B] [--sim BENCHMARK ...] [--out DIR]

Offline metrics with the reference's names (plus rank correlation, closer-than accuracy, sample spread,
per-dataset breakdowns, EMA vs raw weights for training workdirs), pictures of the action distribution
and of the distance head, and closed-loop simulator results next to the expert and random baselines.
Writes OUT/report.json and PNGs. Never needs torch.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from nomad_jax.cli import positive_int, run
from nomad_jax.paths import absolute, as_path, is_remote

REFERENCE_DEFAULTS = "model directory: its model config with the reference's goal_mask_prob 0.5 and alpha 1e-4"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.eval", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="model directory or training workdir")
    ap.add_argument("--data", action="append", help="registry name or TFDS dir (default: the run's datasets)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--num-batches", type=positive_int, default=4)
    ap.add_argument("--batch-size", type=positive_int, default=16)
    ap.add_argument("--pictures", type=int, default=4, help="examples drawn with 30 + 30 samples (0: none)")
    from nomad_jax.sim.benchmark import BENCHMARKS, WORLD_BLOCKS

    ap.add_argument("--sim", action="append", choices=sorted(BENCHMARKS),
                    help="simulator benchmark(s) to run closed-loop")
    ap.add_argument("--sim-episodes", type=positive_int)
    ap.add_argument("--worlds", type=int, default=0, choices=range(WORLD_BLOCKS), metavar="BLOCK",
                    help="block of unseen simulator worlds for --sim (0: the fixed benchmark worlds; docs/simulator.md)")
    ap.add_argument("--out", default="eval_out")
    return ap.parse_args(argv)


def eval_config(checkpoint: Path, model_cfg, datasets: list[str] | None):
    """(TrainConfig, where it came from): a run's own saved config (its objective's goal_mask_prob and
    alpha, its data settings), or for a model directory its model config with the reference defaults."""
    import dataclasses

    from nomad_jax.artifacts import is_model_dir, is_run_dir, read_run_config
    from nomad_jax.training.config import TrainConfig

    if is_run_dir(checkpoint) and not is_model_dir(checkpoint):
        cfg, source = TrainConfig.from_dict(read_run_config(checkpoint)), "the run's saved config"
    else:
        if not datasets:
            raise SystemExit("error: --data is required for a model directory (it does not record its datasets)")
        cfg, source = TrainConfig(), REFERENCE_DEFAULTS
    cfg = dataclasses.replace(cfg, model=model_cfg)
    if datasets:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, datasets=tuple(datasets)))
    return cfg, source


def offline(args, cfg, variables, out: Path, tag: str) -> dict:
    from tqdm import tqdm

    from nomad_jax.data.pipeline import iterate
    from nomad_jax.evaluation.evaluators import DiffusionEvalLosses, SamplingMetrics
    from nomad_jax.training.batches import MODEL_KEYS
    from nomad_jax.training.step import Objective

    datasets = list(cfg.data.datasets)
    sampling, diffusion = SamplingMetrics(cfg.model), DiffusionEvalLosses(Objective.of(cfg))
    first = None
    with iterate(cfg.data, cfg.model, args.split, args.batch_size, seed=0, train=False,
                 drop_remainder=False) as batches:
        for i, batch in enumerate(tqdm(batches, total=args.num_batches, desc=f"eval {tag}", unit="batch")):
            if i >= args.num_batches:
                break
            first = first or batch
            sampling.update(variables, batch)
            diffusion.update(variables, {k: batch[k] for k in MODEL_KEYS})
    if first is None:
        raise SystemExit(f"error: --split {args.split!r} of {datasets} yielded no batch")
    if args.pictures > 0:
        pictures(sampling, variables, first, args.pictures, out / f"pictures_{tag}")
    per = {datasets[k]: v for k, v in sampling.per_dataset().items()}
    return {**sampling.result(), **diffusion.result(), "per_dataset": per}


def pictures(sampling, variables, batch: dict, n: int, pics: Path) -> None:
    """The first n examples' action distributions (30 + 30 samples) and the distance-head histogram."""
    from nomad_jax.evaluation.pictures import action_distribution, distance_histogram

    pics.mkdir(parents=True, exist_ok=True)
    n = min(n, len(batch["obs"]))
    sub = {k: v[:n] for k, v in batch.items()}
    uc, _ = sampling.samples(variables, sub, True, 30)
    gc, gd = sampling.samples(variables, sub, False, 30)
    for i in range(n):
        action_distribution(pics / f"sample_{i}.png", sub["obs"][i, -1], sub["goal"][i], uc[i], gc[i],
                            sub["actions"][i], sub["goal_pos"][i], int(sub["distance"][i]), gd[i])
    distance_histogram(pics / "distance.png", np.array([r["dist_pred"] for r in sampling.rows]),
                       np.array([r["distance"] for r in sampling.rows]))


def closed_loop(args, checkpoint: Path, out: Path, report: dict, write) -> None:
    """Each benchmark for the checkpoint, the expert and a random walk; the report is rewritten after
    every one, so an interrupted evaluation keeps what it finished."""
    from nomad_jax.runtime.sim_policy import NoMaDSimPolicy
    from nomad_jax.sim.benchmark import run_benchmark
    from nomad_jax.sim.policies import builtin_policy

    res = report.setdefault("closed_loop", {})
    for name in args.sim:
        res[name] = {}
        for label, policy in (("checkpoint", NoMaDSimPolicy.from_checkpoint(checkpoint)),
                              ("expert", builtin_policy("expert")), ("random", builtin_policy("random"))):
            rep = run_benchmark(name, policy, out / "sim" / name / label, args.sim_episodes, worlds=args.worlds)
            res[name][label] = rep["summary"]
            write()


def learning_curve(checkpoint: Path, cfg, out: Path) -> None:
    """OUT/learning_curve.png from a training run's metrics.jsonl (nothing for a model directory)."""
    from nomad_jax.artifacts import read_metrics
    from nomad_jax.evaluation.pictures import learning_curve as draw

    records = read_metrics(checkpoint)
    if records:
        draw(out / "learning_curve.png", records, cfg.batch_size)


@run
def main(argv=None) -> int:
    from nomad_jax.artifacts import load_variants

    args = parse_args(argv)
    ckpt, out = absolute(args.checkpoint, "--checkpoint"), as_path(args.out, "--out")
    if is_remote(out):
        raise ValueError(f"--out {args.out}: the report and its pictures are written to a local directory")
    try:
        variants = load_variants(ckpt)  # {'ema', 'raw'} of a run, {'model'} of a model directory
        cfg, source = eval_config(ckpt, next(iter(variants.values()))[0], args.data)
    except (FileNotFoundError, ValueError) as e:
        raise ValueError(f"--checkpoint {ckpt}: {e}") from None
    from nomad_jax.data.pipeline import check_datasets
    from nomad_jax.staging import check_output

    try:
        check_datasets(cfg.data, (args.split,), cfg.model)
    except (FileNotFoundError, ValueError) as e:
        where = "--data" if args.data else f"the datasets {list(cfg.data.datasets)} of {source}"
        hint = "" if args.data else "; pass --data with the dataset's absolute path (or registry name)"
        raise ValueError(f"--split {args.split} of {where}: {e}{hint}") from None
    # results may be rewritten in place, but never into what is evaluated
    check_output(out, flag="--out", inputs=(ckpt, *cfg.data.datasets), overwrite=True)
    out.mkdir(parents=True, exist_ok=True)
    report = {"checkpoint": str(ckpt), "split": args.split, "worlds": args.worlds, "datasets": list(cfg.data.datasets),
              "config": source, "goal_mask_prob": cfg.goal_mask_prob, "alpha": cfg.alpha,
              "data": json.loads(json.dumps(cfg.data.__dict__, default=list)), "offline": {}}

    def write():
        (out / "report.json").write_text(json.dumps(report, indent=2, default=float))

    for tag, (model_cfg, variables, _) in variants.items():
        report["offline"][tag] = offline(args, cfg, variables, out, tag)
    write()
    learning_curve(ckpt, cfg, out)
    if args.sim:
        closed_loop(args, ckpt, out, report, write)
    print(json.dumps({"report": str(out / "report.json"), **{t: {k: v for k, v in r.items() if k != "per_dataset"}
                                                            for t, r in report["offline"].items()}}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
