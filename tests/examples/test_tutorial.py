"""docs/writing-an-adapter.md word for word: its shell steps copy and rename the template,
each marked code block (``<!-- tutorial: FILE OP ARGS -->``) is applied where the text says,
and the adapter that results passes the whole contract suite."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "writing-an-adapter.md"
MARKED = re.compile(r"<!-- tutorial: (\S+) (\S+) ?(.*?) -->\n```python\n(.*?)```", re.S)


def _shell_steps(doc: str) -> str:
    block = re.search(r"```bash\n(mkdir -p ~/src.*?)```", doc, re.S)
    assert block, "the copy-and-rename step is missing from the tutorial"
    return block.group(1)


def _def_extent(lines: list[str], name: str) -> tuple[int, int]:
    line_of_def = next(i for i, line in enumerate(lines) if re.match(rf"\s*def {name}\(", line))
    indent = len(lines[line_of_def]) - len(lines[line_of_def].lstrip())
    start, end = line_of_def, line_of_def + 1
    while start > 0 and lines[start - 1].strip().startswith("@"):
        start -= 1
    while end < len(lines) and (not lines[end].strip() or len(lines[end]) - len(lines[end].lstrip()) > indent
                                or lines[end].lstrip().startswith(('"""', ")"))):
        end += 1
    while end > start and not lines[end - 1].strip():
        end -= 1
    return start, end


def apply(source: str, op: str, args: list[str], block: str) -> str:
    lines = source.splitlines()
    new = block.rstrip("\n").splitlines()
    if op == "replace-def":
        a, b = _def_extent(lines, args[0])
    elif op == "replace-lines":
        a = next(i for i, line in enumerate(lines) if args[0] in line)
        b = next(i for i in range(a, len(lines)) if args[1] in lines[i]) + 1
    elif op == "replace-to-end":
        a, b = next(i for i, line in enumerate(lines) if args[0] in line), len(lines)
    else:
        raise AssertionError(f"unknown tutorial step {op!r}")
    return "\n".join(lines[:a] + new + lines[b:]) + "\n"


def _run_suite(src: Path) -> None:
    """Every clause on the tutorial's adapter, imported from ``src`` (one example each: the
    full draw runs on the example adapter, whose code this is)."""
    import importlib

    from wamcore.contract import CLAUSES, ContractSubject, run_clause

    sys.path.insert(0, str(src))
    try:
        module = importlib.import_module("wamcore_mysmol.adapter")
        subject = ContractSubject(module.MySmolAdapter)
        for key in CLAUSES:
            run_clause(key, subject, examples=1)
    finally:
        sys.path.remove(str(src))
        for name in [m for m in sys.modules if m.split(".")[0] == "wamcore_mysmol"]:
            del sys.modules[name]


def test_the_tutorial_builds_an_adapter_that_passes_the_suite(tmp_path):
    doc = DOC.read_text()
    home = tmp_path / "home"
    home.mkdir()
    script = _shell_steps(doc).replace("/path/to/wamcore", shlex.quote(str(ROOT)))
    subprocess.run(["bash", "-euc", script], cwd=home, env={"HOME": str(home), "PATH": "/usr/bin:/bin"}, check=True)
    pkg = home / "src" / "wamcore-mysmol" / "wamcore_mysmol"
    assert "class MySmolAdapter" in (pkg / "adapter.py").read_text(), "the rename misses the CamelCase class name"
    steps = MARKED.findall(doc)
    assert len(steps) >= 8, f"only {len(steps)} marked code blocks"
    for file, op, args, block in steps:
        target = pkg / file
        target.write_text(apply(target.read_text(), op, shlex.split(args), block))
    for file in ("adapter.py", "tiny.py"):
        assert "TODO" not in (pkg / file).read_text(), f"{file} still has a TODO"
    _run_suite(pkg.parent)
