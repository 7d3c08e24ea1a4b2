"""The package's imports point down the control loop: config -> model -> control -> estimation / comms -> bridge
-> onboard, with sim, emulator, fly, lab and faults above. An import of a higher layer from a lower one fails here,
deferred (function-level) imports included."""

from __future__ import annotations

import ast
from pathlib import Path

import flightstack

PACKAGE = Path(flightstack.__file__).resolve().parent

#: Layer of each top-level module or subpackage of ``flightstack`` (a module may import its own layer and below).
LAYERS = {
    "errors": 0, "enums": 0, "bounds": 0, "stats": 0, "records": 0,
    "config": 1, "frames": 1,
    "model": 2,
    "control": 3,
    "estimation": 4, "comms": 4,
    "bridge": 5, "mission": 5, "summary": 5,
    "onboard": 6,
    "sim": 7, "emulator": 7, "fly": 7, "lab": 7, "faults": 7, "hil": 7, "fuzz": 7,
    "cli": 8, "__main__": 8,
}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "flightstack":
        return None
    if len(parts) == 1:
        return 0  # the package itself (its __init__ imports nothing of its own)
    return LAYERS[parts[1]]


def _imports(path: Path) -> list[tuple[str, int]]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.module, node.lineno))
        elif isinstance(node, ast.Import):
            found.extend((alias.name, node.lineno) for alias in node.names)
    return found


def test_every_module_of_the_package_has_a_layer():
    tops = {p.stem if p.is_file() else p.name for p in PACKAGE.iterdir()
            if (p.suffix == ".py" and p.stem != "__init__") or (p.is_dir() and (p / "__init__.py").exists())}
    assert tops == set(LAYERS)


def test_no_module_imports_a_higher_layer():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        module = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        own = _layer(module)
        for target, line in _imports(path):
            theirs = _layer(target)
            if own is not None and theirs is not None and theirs > own:
                upward.append(f"{module}:{line} imports {target}")
    assert upward == []
