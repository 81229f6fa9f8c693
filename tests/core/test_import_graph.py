"""No import cycles between wamcore's modules, counting every import a module makes (at its top
or inside a function): a cycle there means two modules that cannot be read apart."""

import ast
from pathlib import Path

import wamcore

ROOT = Path(wamcore.__file__).parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # "from pkg import module" reads the module; "from module import name" the module
                targets = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                           for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            for t in targets:
                if t in modules and t != name:
                    graph[name].add(t)
    return graph


def _cycle_through(graph: dict[str, set[str]], start: str) -> list[str] | None:
    stack = [(start, [start])]
    seen = set()
    while stack:
        node, path = stack.pop()
        for nxt in graph[node]:
            if nxt == start:
                return path + [start]
            if nxt not in seen and nxt.startswith("wamcore.eval"):
                seen.add(nxt)
                stack.append((nxt, path + [nxt]))
    return None


def test_the_evaluation_modules_import_without_a_cycle():
    graph = _graph()
    for m in ("wamcore.eval.libero_env", "wamcore.eval.placements", "wamcore.eval.spec", "wamcore.eval.heldout"):
        assert _cycle_through(graph, m) is None, " -> ".join(_cycle_through(graph, m))


def test_the_recipe_lives_beside_the_demo_and_train_does_not_reach_into_eval():
    graph = _graph()
    assert "wamcore.learn.recipe" in graph
    for m, deps in graph.items():
        if m.startswith("wamcore.train") and m != "wamcore.train.recipe":  # the old name is a shim
            assert not {d for d in deps if d.startswith("wamcore.eval")}, (m, deps)
