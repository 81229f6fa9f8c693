"""The import graph of every module under wamcore/, read from the source (ast), counting every
import a module makes, at its top or inside a function: no cycles (two modules that cannot be
read apart), and no import up the layers README.md draws (a lower layer that needs a higher one:
the policy layer loading training checkpoints, say)."""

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


MODULES = {_module_name(p): p for p in ROOT.rglob("*.py")}

#: lowest first, in the order README.md's package drawing lists them (checked below); a module
#: may import its own layer and those below. A module's layer is that of its longest listed prefix.
LAYERS = [
    # what everything reads: errors, atomic files, the spec models, the policy protocol
    ["wamcore", "wamcore.errors", "wamcore.io", "wamcore.deprecation", "wamcore.protocol", "wamcore.specs",
     "wamcore.overrides"],
    ["wamcore.adapter"], ["wamcore.backbone"], ["wamcore.plugins"], ["wamcore.contract"], ["wamcore.configs"],
    ["wamcore.vision"], ["wamcore.world"], ["wamcore.action"],  # the expert's DiT reuses the world's layers
    ["wamcore.data"],  # below policy: the runtime normalises with data.normalize
    ["wamcore.policy"], ["wamcore.scripted"], ["wamcore.train"],
    ["wamcore.export"],  # exports are made from and loaded beside training checkpoints
    # hub.py publishes an export with its evaluation summary and resolves the hub ids eval names
    ["wamcore.eval", "wamcore.export.hub"],
    ["wamcore.serve"], ["wamcore.bench"], ["wamcore.demo"], ["wamcore.learn"], ["wamcore.cli"],
]
#: old names of moved modules, kept importable: they re-export their new home (a higher layer),
#: and nothing in wamcore may import them
SHIMS = {"wamcore.train.recipe": "wamcore.learn.recipe"}
#: module -> (new home, names): functions that moved up a layer, still served under the old name
#: by the module's ``__getattr__`` with a deprecation warning (that lazy import is the only edge
#: not counted); nothing in wamcore may import them from the old place
MOVED_NAMES = {"wamcore.policy": ("wamcore.export.loader", {"load_policy"}),
               "wamcore.policy.runtime": ("wamcore.export.loader", {"load_policy", "load_training_policy"})}


def _imports(name: str, path: Path) -> set[str]:
    """The wamcore modules ``name`` imports anywhere in its source (relative imports resolved;
    ``from pkg import module`` counts the module, ``from module import name`` the module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.split(".")
                parent = parent[: len(parent) - (node.level - 1)]
                base = ".".join(parent + ([node.module] if node.module else []))
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        for t in names:
            while t and t not in MODULES:  # "import wamcore.a.b.name": the nearest module
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def _graph() -> dict[str, set[str]]:
    graph = {name: _imports(name, path) for name, path in MODULES.items()}
    for old, (new, _) in MOVED_NAMES.items():
        graph[old].discard(new)
    return graph


def _layer(module: str) -> int:
    best, found = -1, None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, found = len(prefix), i
    assert found is not None, f"{module} is in no layer of LAYERS: place it"
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_the_scan_sees_the_whole_package():
    graph = _graph()
    assert len(graph) > 100 and "wamcore.cli.main" in graph and "wamcore.data.lerobot.reader" in graph
    # relative imports and imports inside functions count
    assert "wamcore.data.normalize" in graph["wamcore.data.windows"]
    assert {"wamcore.export.loader", "wamcore.export.hub"} <= graph["wamcore.eval.policies"]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_layers_are_the_order_readme_draws():
    readme = (ROOT.parent / "README.md").read_text(encoding="utf-8")
    start = readme.index("```\nwamcore/\n")
    drawing = readme[start:readme.index("```\n", start + 4)]
    drawn = [f"wamcore.{ln.split()[0].rstrip('/').removesuffix('.py')}" for ln in drawing.splitlines()[2:]
             if ln.startswith("  ") and not ln.startswith("   ")]
    listed = [p for layer in LAYERS for p in layer if p in drawn]
    assert listed == drawn, f"README.md draws {drawn}; LAYERS orders them {listed}"


def test_no_module_imports_itself_back():
    cycles = _cycles(_graph())
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_no_import_goes_up_the_layers():
    graph = _graph()
    up = sorted(f"{m} -> {d}" for m, deps in graph.items() if m not in SHIMS
                for d in deps if _layer(d) > _layer(m))
    assert not up, "imports up the layers (tests/core/test_import_graph.py LAYERS):\n" + "\n".join(up)


def test_moved_names_are_only_served_to_callers_outside_wamcore():
    import importlib
    import warnings

    for old, (new, names) in MOVED_NAMES.items():
        for name, path in MODULES.items():
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ImportFrom) and node.module == old:
                    used = names & {a.name for a in node.names}
                    assert not used, f"{name} imports {sorted(used)} from {old}; import them from {new}"
        for n in names:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                got = getattr(importlib.import_module(old), n)
            assert got is getattr(importlib.import_module(new), n)
            assert any(new in str(w.message) for w in caught), (old, n)


def test_the_shims_are_only_old_names():
    graph = _graph()
    for shim, new in SHIMS.items():
        assert graph[shim] <= {new} | {m for m in graph if _layer(m) <= _layer(shim)}, shim
        assert not [m for m, deps in graph.items() if shim in deps], f"wamcore imports the old name {shim}"


def test_the_recipe_lives_beside_the_demo_and_train_does_not_reach_into_eval():
    graph = _graph()
    assert "wamcore.learn.recipe" in graph
    for m, deps in graph.items():
        if m.startswith("wamcore.train") and m != "wamcore.train.recipe":  # the old name is a shim
            assert not {d for d in deps if d.startswith("wamcore.eval")}, (m, deps)
