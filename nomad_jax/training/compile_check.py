"""Check a training configuration on a slice before paying for it: compile both programs of the train step
for a `--topology` (`training.topology`: a TPU slice from any host, no TPU needed), and report what XLA's
compiled programs say per chip (memory, FLOPs, bytes, collectives) with a roofline estimate of the step.

    python -m nomad_jax.train --config nomad --compile-only --topology v5e:16x16 batch_size=8192

Measured by the compiler: memory (per chip: arguments, temporaries, outputs, code, peak), FLOPs and bytes
accessed (XLA's cost analysis, per chip), the collectives in the programs. Estimated: the step time (the
larger of FLOPs / peak and bytes / bandwidth of each program, from the chip's public figures), and what
follows from it. Nothing here has run on the chips.
"""

from __future__ import annotations

import dataclasses
import re
import time

from nomad_jax.training.config import TrainConfig
from nomad_jax.training.topology import GiB, Target, target

COLLECTIVES = ("all-reduce", "all-gather", "reduce-scatter", "all-to-all", "collective-permute")
_DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
                "s64": 8, "u64": 8, "f64": 8, "c64": 8, "c128": 16}
_ARRAY = re.compile(r"\b(pred|[su](?:8|16|32|64)|bf16|f16|f32|f64|c64|c128)\[([\d,]*)\]")
# `%name = SHAPE opcode(operands), attributes`, the shape a single array or a tuple of them
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.+?)\s+([a-z][a-z0-9\-]*)\((.*)$")
_TRIP_COUNT = re.compile(r'"known_trip_count":\{"n":"(\d+)"')
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
# The public figure the estimated speed uses per sample and epoch: the reference's five datasets
# (GNM, Shah et al. 2023, table 1; SACSoN, Hirose et al. 2023), hours of driving at the 4 Hz they train on.
REFERENCE_DATASET_HOURS = {"recon": 25.0, "go_stanford": 14.0, "cory_hall": 1.2, "tartan_drive": 5.0, "sacson": 75.0}
REFERENCE_EPOCH_SAMPLES = round(sum(REFERENCE_DATASET_HOURS.values()) * 3600 * 4)


def array_bytes(shape: str) -> int:
    """Bytes of every array in an HLO shape string (a tuple's elements summed)."""
    total = 0
    for dtype, dims in _ARRAY.findall(shape):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * _DTYPE_BYTES[dtype]
    return total


@dataclasses.dataclass
class HloSummary:
    collectives: dict  # kind -> {"count", "bytes": result bytes per chip, "largest": its largest result array}
    loop_trip_counts: list  # of every while loop (-1 where it cannot be read off the program)
    fusions: list  # (bytes of operands + result, name, kind), largest first: where the bytes go
    prefetch_bytes: int = 0  # arrays copied into on-chip memory (memory space S(1)) before their use


def summarize_hlo(text: str, top: int = 10) -> HloSummary:
    """Collectives, loops and the largest fusions of a compiled program's HLO text (`compiled.as_text()`).
    An asynchronous collective counts once, by its `-done` (whose shape is the result)."""
    sizes, collectives, fusions, trips, prefetch = {}, {}, [], [], 0
    lines = text.splitlines()
    rows = [m for m in map(_INSTRUCTION.match, lines) if m]
    bodies, current = {}, None  # computation name -> its lines (for the loop conditions' bounds)
    for line in lines:
        head = None if line.startswith(" ") else _COMPUTATION.match(line)
        if head:
            current = bodies.setdefault(head.group(1), [])
        elif current is not None:
            current.append(line)
    for m in rows:
        sizes[m.group(1)] = array_bytes(m.group(2))
    for m in rows:
        name, shape, op, rest = m.groups()
        if op == "while":
            known = _TRIP_COUNT.findall(rest)
            cond = re.search(r"condition=%([\w.\-]+)", rest)
            # TPU executables carry no trip count: a scan's condition compares its counter with one constant
            bound = re.findall(r"s32\[\]\S* constant\((\d+)\)", "\n".join(bodies.get(cond.group(1), []))) if cond else []
            trips += [int(n) for n in known] if known else [int(bound[0])] if len(bound) == 1 else [-1]
        base = op.removesuffix("-done").removesuffix("-start")
        if base in COLLECTIVES and not op.endswith("-start"):
            c = collectives.setdefault(base, {"count": 0, "bytes": 0, "largest": ""})
            c["count"] += 1
            c["bytes"] += sizes[name]
            for dtype, dims in _ARRAY.findall(shape):  # the largest single array the kind moves
                if array_bytes(f"{dtype}[{dims}]") > array_bytes(c["largest"]):
                    c["largest"] = f"{dtype}[{dims}]"
        elif op in ("copy-start", "slice-start"):  # ((source), destination, context): a move between memories
            arrays = re.findall(r"(?:pred|[su](?:8|16|32|64)|bf16|f16|f32|f64)\[[\d,]*\]\{[^}]*\}", shape)
            if len(arrays) > 1 and "S(1)" in arrays[1]:
                prefetch += array_bytes(arrays[1])
        elif op == "fusion":
            operands = re.findall(r"%([\w.\-]+)", rest.split("),", 1)[0])
            kind = re.search(r"kind=(\w+)", rest)
            fusions.append((sizes[name] + sum(sizes.get(o, 0) for o in operands), name, kind.group(1) if kind else ""))
    fusions.sort(reverse=True)
    return HloSummary(collectives, trips, fusions[:top], prefetch)


def analyse(program) -> dict:
    """Per-chip memory and cost of one compiled program, and its HLO summary."""
    mem = program.memory_analysis()
    cost = program.cost_analysis()
    cost = (cost[0] if isinstance(cost, (list, tuple)) else cost) or {}
    args, out, alias, temp = (mem.argument_size_in_bytes, mem.output_size_in_bytes, mem.alias_size_in_bytes,
                              mem.temp_size_in_bytes)
    peak = getattr(mem, "peak_memory_in_bytes", 0) or args + out - alias + temp
    hlo = summarize_hlo(program.as_text())
    return {"hbm_bytes": {"arguments": args, "outputs": out, "aliased": alias, "temporaries": temp,
                          "code": mem.generated_code_size_in_bytes, "peak": peak,
                          "in_use": peak + mem.generated_code_size_in_bytes},
            "flops": float(cost.get("flops", 0.0)), "bytes_accessed": float(cost.get("bytes accessed", 0.0)),
            "collectives": hlo.collectives, "loop_trip_counts": hlo.loop_trip_counts,
            # XLA counts a prefetched array three times (the copy's read and write, its user's read) where
            # HBM serves it once: an estimate of HBM traffic takes the other two off
            "prefetch_bytes": hlo.prefetch_bytes,
            "hbm_bytes_estimate": max(float(cost.get("bytes accessed", 0.0)) - 2 * hlo.prefetch_bytes, 0.0),
            # the TPU compiler's own time estimate, where it gives one (it reports < 0 where it has none)
            "xla_optimal_seconds": cost["optimal_seconds"] if cost.get("optimal_seconds", -1) > 0 else None,
            "top_fusions": [{"name": n, "kind": k, "bytes": b} for b, n, k in hlo.fusions]}


def roofline(programs: dict, tgt: Target, per_chip_batch: int) -> dict | None:
    """The step time estimate: each program at the larger of FLOPs / peak and bytes / bandwidth, in turn."""
    chip = tgt.chip
    if chip is None:
        return None
    parts = {name: max(p["flops"] / chip.peak_bf16_flops, p["bytes_accessed"] / chip.hbm_bytes_per_s)
             for name, p in programs.items()}
    step_s = sum(parts.values())
    flops = sum(p["flops"] for p in programs.values())
    nbytes = sum(p["bytes_accessed"] for p in programs.values())
    per_chip = per_chip_batch / step_s
    chips = len(tgt.devices)
    return {"is_estimate": True, "step_s": step_s, "programs_s": parts,
            "bound": "memory bandwidth" if nbytes / chip.hbm_bytes_per_s > flops / chip.peak_bf16_flops else "compute",
            "flops_per_byte": flops / max(nbytes, 1.0),
            "chip_flops_per_byte": chip.peak_bf16_flops / chip.hbm_bytes_per_s,
            "samples_per_s_per_chip": per_chip, "samples_per_s_per_slice": per_chip * chips,
            "host_input_samples_per_s": per_chip * chips / tgt.hosts,
            "reference_epoch_samples": REFERENCE_EPOCH_SAMPLES,
            "hours_per_reference_epoch": REFERENCE_EPOCH_SAMPLES / (per_chip * chips) / 3600,
            "chip": dataclasses.asdict(chip)}


LEVERS = ("lower batch_size, raise --fsdp (shards parameters and optimizer state), or set model.encoder_chunk=N "
          "(frames per encoder chunk: keeps only the chunks' inputs for the backward pass)")


def fit_error(report: dict) -> str | None:
    """The one-line refusal of a configuration whose step does not fit a chip's memory, or None."""
    cap = report["hbm_capacity_bytes"]
    if cap is None or report["hbm_in_use_bytes"] <= cap:
        return None
    worst = max(report["programs"].items(), key=lambda kv: kv[1]["hbm_bytes"]["in_use"])
    mem = worst[1]["hbm_bytes"]
    gib = lambda b: f"{b / GiB:.2f} GiB"  # noqa: E731
    return (f"--topology {report['topology']}: the {worst[0]} program needs {gib(mem['in_use'])} per chip (arguments "
            f"{gib(mem['arguments'])}, temporaries {gib(mem['temporaries'])}, outputs {gib(mem['outputs'])}, code "
            f"{gib(mem['code'])}) of the chip's {gib(cap)} at {report['batch']['per_chip']} samples per chip; {LEVERS}")


def compile_check(cfg: TrainConfig, topology: str) -> dict:
    """Compiles the step of `cfg` for `topology` and reports it (module docstring). A global batch that
    the chips cannot split evenly is refused before compiling."""
    from nomad_jax.training.batches import batch_spec
    from nomad_jax.training.mesh import DATA, FSDP, batch_sharding, make_mesh
    from nomad_jax.training.state import abstract_train_state
    from nomad_jax.training.step import Objective, compile_train_step

    tgt = target(topology)
    chips = len(tgt.devices)
    if cfg.batch_size % chips:
        raise ValueError(f"batch_size={cfg.batch_size} does not split over the {chips} chips of --topology "
                         f"{topology}: choose a multiple of {chips}")
    mesh = make_mesh(cfg.fsdp, tgt.devices)
    state, shardings = abstract_train_state(cfg, mesh)
    per_chip = cfg.batch_size // chips
    t0 = time.perf_counter()
    try:
        step = compile_train_step(cfg, mesh, shardings, state, batch_spec(cfg, batch_sharding(mesh)))
    except Exception as e:  # the TPU compiler refuses a program that cannot fit: say so with its numbers
        text = str(e)
        if "RESOURCE_EXHAUSTED" not in text:
            raise
        need = re.search(r"required for HLO temporaries \(([\d.]+\w?)\) exceeds available HBM \(([\d.]+\w?)\)", text)
        numbers = (f"{need.group(1)} of temporaries per chip, over the {need.group(2)} of HBM the chip leaves them"
                   if need else text.strip().splitlines()[0][:200])
        raise ValueError(f"--topology {topology}: the train step does not fit at {per_chip} samples per chip: "
                         f"{numbers}; {LEVERS}") from None
    compile_s = time.perf_counter() - t0
    programs = {"gradients": analyse(step.grads), "update": analyse(step.update)}
    parameters = state.params.layout.parameters
    objective = Objective.of(cfg, mesh)
    in_use = max(p["hbm_bytes"]["in_use"] for p in programs.values())
    loops = [n for p in programs.values() for n in p["loop_trip_counts"] if n != 1]  # -1: a loop of unknown count
    report = {
        "topology": topology, "platform": tgt.platform, "device_kind": tgt.devices[0].device_kind,
        "chips": chips, "hosts": tgt.hosts, "mesh": {DATA: mesh.shape[DATA], FSDP: mesh.shape[FSDP]},
        "batch": {"global": cfg.batch_size, "per_chip": per_chip},
        "parameters": parameters,
        "packed_elements": state.params.layout.elements,  # the buffers' elements, each leaf on whole rows
        # what the update pays per parameter: one dense AdamW + EMA pass reads 5 and writes 4 float32s (36)
        "update_bytes_per_parameter": programs["update"]["bytes_accessed"] / parameters,
        "compute_dtype": objective.compute_dtype,
        "forms": {k: getattr(objective.model, k) for k in ("depthwise_impl", "conv_impl", "encoder_chunk",
                                                          "batch_shards")},
        "hbm_in_use_bytes": in_use,
        "hbm_capacity_bytes": tgt.chip.hbm_bytes if tgt.chip else None,
        "temporaries_bytes": max(p["hbm_bytes"]["temporaries"] for p in programs.values()),
        "per_step_per_chip": {
            "flops": sum(p["flops"] for p in programs.values()),
            "bytes_accessed": sum(p["bytes_accessed"] for p in programs.values()),
            "collective_bytes": sum(c["bytes"] for p in programs.values() for c in p["collectives"].values()),
            # XLA's cost analysis counts a loop's body once, whatever its trip count
            "cost_counts_loop_bodies_once": bool(loops), "loop_trip_counts": loops},
        "programs": programs,
        "estimate": roofline(programs, tgt, per_chip),
        "compile_s": compile_s,
    }
    report["fits"] = fit_error(report) is None
    return report


def batch_sweep(cfg: TrainConfig, topology: str, per_chip: tuple[int, ...]) -> dict:
    """`compile_check` at each per-chip batch of `per_chip` (the global batch that many times the chips),
    the estimated samples/s per chip of each that fits, and the best of them: the per-chip batch a run
    on this slice should use (`--per-chip-batches`)."""
    chips = len(target(topology).devices)
    rows = []
    for n in per_chip:
        try:
            report = compile_check(dataclasses.replace(cfg, batch_size=n * chips), topology)
        except ValueError as e:  # the compiler's own refusal: does not fit
            rows.append({"per_chip": n, "fits": False, "why": str(e)})
            continue
        est = report["estimate"] or {}
        rows.append({"per_chip": n, "fits": report["fits"], "hbm_in_use_bytes": report["hbm_in_use_bytes"],
                     "bytes_per_sample": report["per_step_per_chip"]["bytes_accessed"] / n,
                     "step_s": est.get("step_s"), "samples_per_s_per_chip": est.get("samples_per_s_per_chip"),
                     "is_estimate": True})
    fitting = [r for r in rows if r["fits"] and r.get("samples_per_s_per_chip")]
    best = max(fitting, key=lambda r: r["samples_per_s_per_chip"], default=None)
    return {"topology": topology, "per_chip_batches": rows, "best_per_chip_batch": best and best["per_chip"],
            "best_global_batch": best and best["per_chip"] * chips,
            "why": "the highest estimated samples/s per chip of the per-chip batches that fit" if best else
                   "none of the per-chip batches fits"}
