"""docs/scaling.md's table and docs/scaling.png from compile-only reports of the `nomad` preset.

    python docs/scaling.py run [--reverse]  # compile what docs/scaling/ lacks (~5 min each; two runs, one
                                            # --reverse, share a 2-core host)
    python docs/scaling.py render   # the markdown table on stdout, the plot to docs/scaling.png

Each report is `python -m nomad_jax.train --config nomad --compile-only --topology T batch_size=B`, kept as
docs/scaling/<T>_<B>.json. Per-chip figures at a fixed per-chip batch do not depend on the slice's size
(pinned by tests/test_topology.py, and by the v5e compiles at 32 per chip from 4 to 256 chips here), so a
row whose (chip, per-chip batch) was compiled on another slice of that chip takes its figures from there
and says so.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPORTS = HERE / "scaling"
# (name, topology, chips); the slices a NoMaD user would train on, smallest first per chip
SLICES = [("v5e-4", "v5e:2x2", 4), ("v5e-16", "v5e:4x4", 16), ("v5e-64", "v5e:8x8", 64),
          ("v5e-256", "v5e:16x16", 256), ("v4-32", "v4:2x2x4", 16), ("v4-128", "v4:4x4x4", 64),
          ("v5p-64", "v5p:2x4x4", 32), ("v6e-256", "v6e:16x16", 256)]
REFERENCE_BATCH = 256
CHUNKED = "model.encoder_chunk=16"  # the encoder as a scan over 16-frame chunks, cut per chip (the plot's second line)
# Compiled in this order (the acceptance pair, the v5e-4's per-chip batches from 16 to 256 for the batch
# choice, the table's 32 and 64 per chip on each chip's smallest slice, the reference's global 256 on every
# slice, then the v5e points of the plot); everything else is derived.
SWEEP = (16, 32, 64, 128, 256)  # per-chip batches compiled on the v5e-4 (the `--per-chip-batches` table)
COMPILES = [("v5e:2x2", 128), ("v5e:16x16", 8192), ("v5e:2x2", 256), ("v5e:2x2", 512), ("v5e:2x2", 64),
            ("v5e:2x2", 1024), ("v4:2x2x4", 512), ("v4:2x2x4", 1024),
            ("v5p:2x4x4", 1024), ("v5p:2x4x4", 2048), ("v6e:2x2", 128), ("v6e:2x2", 256), ("v5e:4x4", 256),
            ("v5e:8x8", 256), ("v5e:16x16", 256), ("v4:2x2x4", 256), ("v4:4x4x4", 256), ("v5p:2x4x4", 256),
            ("v6e:16x16", 256), ("v5e:4x4", 512), ("v5e:8x8", 2048),
            ("v5e:2x2", 128, CHUNKED), ("v5e:16x16", 8192, CHUNKED)]


def path(topology: str, batch: int, override: str = "") -> Path:
    tag = f"_{override.replace('model.', '').replace('=', '')}" if override else ""
    return REPORTS / f"{topology.replace(':', '_')}_{batch}{tag}.json"


def run(reverse: bool = False) -> None:
    """Compiles what docs/scaling/ lacks; a second `run --reverse` works the list from the other end (a
    `.running` claim keeps the two off each other's compiles)."""
    REPORTS.mkdir(exist_ok=True)
    for topology, batch, *override in COMPILES[::-1] if reverse else COMPILES:
        out = path(topology, batch, *override)
        claim = out.with_suffix(".running")
        if out.exists():
            continue
        try:
            claim.touch(exist_ok=False)
        except FileExistsError:
            continue
        print(f"compiling nomad for {topology} at batch_size={batch}", file=sys.stderr, flush=True)
        try:
            res = subprocess.run([sys.executable, "-m", "nomad_jax.train", "--config", "nomad", "--compile-only",
                                  "--topology", topology, f"batch_size={batch}", *override], capture_output=True,
                                 text=True)
        finally:
            claim.unlink()
        if res.returncode != 0 and not res.stdout.strip():
            print(res.stderr[-2000:], file=sys.stderr)
            continue
        report = json.loads(res.stdout)
        for p in report["programs"].values():
            p["top_fusions"] = p["top_fusions"][:5]
        out.write_text(json.dumps(report, indent=1))


def reports() -> dict:
    """The default configuration's reports by (chip, per-chip batch), each a list."""
    out = {}
    for f in sorted(REPORTS.glob("*.json")):
        r = json.loads(f.read_text())
        if r["forms"]["encoder_chunk"] == 0:
            out.setdefault((r["device_kind"], r["batch"]["per_chip"]), []).append(r)
    return out


def duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def row(name: str, topology: str, chips: int, per_chip: int, known: dict, kinds: dict, hosts: dict) -> str:
    same = known.get((kinds.get(topology.split(":")[0]), per_chip), [])
    if not same:
        return f"| {name} | {per_chip} | {per_chip * chips} | (not compiled) |||||||"
    # a report of the packed update (it records its bytes per parameter) before an older one
    same = sorted(same, key=lambda r: ("update_bytes_per_parameter" not in r, r["topology"] != topology))
    r = same[0]
    est, step = r["estimate"], r["per_step_per_chip"]
    sps_chip = est["samples_per_s_per_chip"]
    sps_slice = sps_chip * chips
    host_rate = sps_chip * chips / hosts[topology]
    direct = r["topology"] == topology
    src = "compiled" if direct else f"from {r['topology']}"
    if "update_bytes_per_parameter" not in r:  # compiled before the update was packed: its figures are that step's
        src += ", leaf-by-leaf update (not recompiled)"
    mib = r["hbm_in_use_bytes"] / 2**20
    return (f"| {name} | {per_chip} | {per_chip * chips} | {mib:,.0f} MiB of {r['hbm_capacity_bytes'] / 2**30:.0f} GiB "
            f"| {est['step_s'] * 1e3:.1f} ms | {sps_chip:,.0f} | {sps_slice:,.0f} | {step['collective_bytes'] / 2**20:.1f} MiB "
            f"| {host_rate:,.0f} | {duration(est['reference_epoch_samples'] / sps_slice)} | {src} |")


def render() -> None:
    from nomad_jax.training.topology import target

    hosts = {t: target(t).hosts for _, t, _ in SLICES}
    known = reports()
    kinds = {r["topology"].split(":")[0]: r["device_kind"] for rs in known.values() for r in rs}
    print("| slice | per chip | global batch | HBM in use per chip (compiler) of capacity | step (est.) | samples/s per chip "
          "(est.) | samples/s per slice (est.) | collective bytes per step per chip | input samples/s per host "
          "(est.) | reference epoch (est.) | figures |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name, topology, chips in SLICES:
        per_chips = sorted({32, 64, REFERENCE_BATCH // chips} - {0})
        for per_chip in per_chips:
            print(row(name, topology, chips, per_chip, known, kinds, hosts))
    print()
    sweep()
    plot()


def sweep() -> None:
    """The v5e-4 at each per-chip batch of `SWEEP`: what `--per-chip-batches` reports, and the best."""
    rows = []
    for per_chip in SWEEP:
        f = path("v5e:2x2", per_chip * 4)
        if f.exists():
            r = json.loads(f.read_text())
            rows.append((per_chip, r))
    best = max((r["estimate"]["samples_per_s_per_chip"], n) for n, r in rows if r["fits"])[1] if rows else None
    print("| per chip | HBM in use per chip (compiler) | bytes accessed per sample (XLA) | update bytes per parameter "
          "| step (est.) | samples/s per chip (est.) |")
    print("|---|---|---|---|---|---|")
    for n, r in rows:
        per = r["per_step_per_chip"]["bytes_accessed"] / n
        mark = " **best**" if n == best else ""
        print(f"| {n}{mark} | {r['hbm_in_use_bytes'] / 2**20:,.0f} MiB | {per / 1e6:.0f} MB "
              f"| {r['update_bytes_per_parameter']:.1f} | {r['estimate']['step_s'] * 1e3:.1f} ms "
              f"| {r['estimate']['samples_per_s_per_chip']:,.0f} |")


def plot() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v5e = [r for r in (json.loads(f.read_text()) for f in REPORTS.glob("v5e_*.json")) if "update_bytes_per_parameter" in r]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    lines = ((0, "o-", "nomad, 32 per chip, encoder unchunked (the default)"),
             (16, "s--", "nomad, 32 per chip, encoder in 16-frame chunks per chip"))
    top = {"temporaries_bytes": 0, "collective_bytes": 0}
    for chunk, style, label in lines:
        pts = sorted(((r["chips"], r) for r in v5e if r["batch"]["per_chip"] == 32 and r["forms"]["encoder_chunk"] == chunk),
                     key=lambda p: p[0])
        if not pts:  # not recompiled since the update was packed
            continue
        for ax, key in zip(axes, top):
            ys = [(r[key] if key in r else r["per_step_per_chip"][key]) / 2**20 for _, r in pts]
            ax.plot([c for c, _ in pts], ys, style, label=label)
            top[key] = max([top[key], *ys])
    for ax, key, name in zip(axes, top, ("temporaries per chip (MiB)", "collective bytes per step per chip (MiB)")):
        ax.set_xscale("log", base=2)
        ax.set_ylim(0, top[key] * 1.35)
        ax.set_xlabel("v5e chips in the slice")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
    fig.suptitle("The train step per chip as the slice grows (XLA's compiled TPU programs, no TPU run)")
    fig.tight_layout()
    fig.savefig(HERE / "scaling.png", dpi=110)


if __name__ == "__main__":
    if sys.argv[1:2] == ["run"]:
        run(reverse="--reverse" in sys.argv)
    else:
        render()
