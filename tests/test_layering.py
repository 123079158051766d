"""The architecture as the imports show it: layers point one way and nothing imports in a circle.

Every import statement of the three packages is read (those inside functions included), so
a lazy import cannot hide an upward dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rplidar_driver", "flightd", "forestsim")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _imports() -> dict[str, set[str]]:
    """module → the modules of the three packages it imports."""
    mods = _modules()
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            edges[name] |= {t for t in targets if t in mods and t != name}
    return edges


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _crossing(src: str, dst: str) -> list[tuple[str, str]]:
    return sorted((a, b) for a, bs in _imports().items() for b in bs
                  if _within(a, src) and _within(b, dst))


def test_the_layers_point_one_way():
    assert _crossing("flightd", "forestsim") == []  # the drone never needs the simulator
    assert _crossing("rplidar_driver", "flightd") == []
    assert _crossing("rplidar_driver", "forestsim") == []
    for upper in ("forestsim.learn", "forestsim.sitl", "forestsim.cli", "forestsim.evaluate"):
        assert _crossing("forestsim.sim", upper) == []  # the world knows nothing of learning
    assert _crossing("forestsim.learn", "forestsim.sitl") == []


def test_no_module_imports_in_a_circle():
    edges = _imports()
    done: set[str] = set()
    cycles: list[list[str]] = []

    def visit(m: str, path: list[str]) -> None:
        for n in sorted(edges[m]):
            if m.startswith(n + "."):
                continue  # a module importing its own package's __init__
            if n in path:
                cycles.append([*path[path.index(n):], n])
            elif n not in done:
                visit(n, [*path, n])
        done.add(m)

    for m in sorted(edges):
        if m not in done:
            visit(m, [m])
    assert cycles == []


def test_the_check_sees_a_lazy_import():
    # the reader is not blind to imports inside functions (how an upward import would hide)
    edges = _imports()
    assert "flightd.policy" in edges["forestsim.runs"]
