"""The package's structure: no import cycle between its subpackages (function-level imports included),
and the library never imports the lab (`research/`), torch, or TensorFlow outside its data layer."""

import ast
import collections
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "nomad_jax"


def imports() -> dict[str, set[tuple[str, str]]]:
    """{subpackage or top-level module: {(what it imports, the file importing it)}} over every import
    statement anywhere in a file."""
    out = collections.defaultdict(set)
    for path in PACKAGE.rglob("*.py"):
        unit = path.relative_to(PACKAGE).with_suffix("").parts[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                out[unit].add((name, str(path.relative_to(PACKAGE.parent))))
    return out


def graph() -> dict[str, set[str]]:
    g = collections.defaultdict(set)
    for unit, found in imports().items():
        for name, _ in found:
            parts = name.split(".")
            if parts[0] == "nomad_jax" and len(parts) > 1 and parts[1] != unit:
                g[unit].add(parts[1])
    return g


def cycle(g: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `g` as a path, or None (depth-first search)."""
    state, stack = {}, []

    def visit(n):
        state[n] = "open"
        stack.append(n)
        for m in sorted(g.get(n, ())):
            if state.get(m) == "open":
                return stack[stack.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        state[n] = "done"
        stack.pop()
        return None

    for n in sorted(g):
        if n not in state and (found := visit(n)):
            return found
    return None


def test_no_import_cycle_between_subpackages():
    g = graph()
    assert {"training", "runtime", "sim", "data", "evaluation"} <= set(g)  # the graph was read
    assert cycle(g) is None, " -> ".join(cycle(g))
    assert cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]  # the search finds one


def test_training_imports_neither_the_simulator_nor_the_recipe():
    """The training library trains what it is given; the recipe (stages, DAgger, the default simulator
    data, `nomad_jax.recipe`) and the simulator sit above it. (The closed-loop evaluator reaches the
    simulator through `evaluation`, which training hands its weights.)"""
    reach = sorted((name, f) for name, f in imports()["training"]
                   if name.split(".")[:2] in (["nomad_jax", "sim"], ["nomad_jax", "recipe"]))
    assert not reach, reach
    assert "training" in graph()["recipe"]  # the recipe is read as a unit of its own, and uses training


def test_the_library_never_imports_the_lab_torch_or_tensorflow_outside_its_data_layer():
    found = imports()
    lab = sorted(f for fs in found.values() for n, f in fs if n.split(".")[0] == "research")
    assert not lab, lab
    torch = sorted(f for fs in found.values() for n, f in fs if n.split(".")[0] == "torch")
    assert not torch, torch
    # TensorFlow: the data layer, and what trains or evaluates from its pipeline
    tf = {u for u, fs in found.items() for n, _ in fs if n.split(".")[0] in ("tensorflow", "tensorflow_datasets")}
    assert tf <= {"data", "training", "bench"}, tf


def test_no_tpu_compiler_noise_whichever_is_imported_first():
    """With the TPU compiler installed (the [tpu] extra, in [dev]) on a host without TPU chips, jax's first
    backend start logs libtpu errors unless nomad_jax's host settings are in place; importing jax first
    and nomad_jax second is quiet as well as the other order."""
    import subprocess
    import sys

    for code in ("import jax; import nomad_jax; jax.devices()", "import nomad_jax; import jax; jax.devices()",
                 "import jax.numpy as jnp; from nomad_jax.models import NoMaD; jnp.zeros(1).block_until_ready()"):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        assert r.returncode == 0 and r.stderr.strip() == "", (code, r.stderr[-1500:])
