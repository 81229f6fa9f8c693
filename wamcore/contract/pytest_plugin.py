"""pytest plugin (entry point ``pytest11``) of the adapter contract suite.

``pytest contract_tests --adapter NAME`` in this repository, or, anywhere wamcore is
installed, ``pytest --pyargs wamcore.contract --adapter NAME``. ``--adapter all`` runs
every installed adapter (the default once the contract tests are collected).

This module loads in every pytest run of an environment with wamcore installed, so it
imports nothing heavy: torch, hypothesis and the adapters load only when ``--adapter``
is given or a contract test is collected, and a foreign project sees no header line.
"""

from __future__ import annotations


import pytest

EXTRA_HINT = "pip install 'wamcore[contract]'"

_measurements: dict[str, dict[str, dict]] = {}
_subjects: dict[str, object] = {}
_subjects_started: list[str] = []


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("wamcore", "wamcore adapter contract suite")
    group.addoption("--adapter", action="append", default=None, metavar="NAME",
                    help="adapter(s) to check: a name, a comma-separated list, or 'all' (default)")
    group.addoption("--contract-examples", type=float, default=1.0, metavar="FACTOR",
                    help="scale the number of hypothesis examples per clause")
    group.addoption("--contract-report", default=None, metavar="FILE",
                    help="write the clause measurements (query-state change, examples drawn, ...) as JSON")


def _requested(config: pytest.Config) -> bool:
    return bool(config.getoption("--adapter"))


def _require_hypothesis() -> None:
    try:
        import hypothesis  # noqa: F401
    except ImportError as exc:
        raise pytest.UsageError(f"the wamcore contract suite needs hypothesis, which is not installed: "
                                f"{EXTRA_HINT}") from exc


def selected_adapters(config: pytest.Config) -> list[str]:
    from wamcore.plugins import UnknownAdapterError, get_adapter_class, list_adapters

    raw = config.getoption("--adapter") or ["all"]
    names = [n.strip() for item in raw for n in item.split(",") if n.strip()]
    if "all" in names:
        return [a.name for a in list_adapters()]
    for n in names:
        try:
            get_adapter_class(n)
        except UnknownAdapterError as exc:
            raise pytest.UsageError(str(exc)) from exc
    return names


def pytest_configure(config: pytest.Config) -> None:
    if _requested(config):
        _require_hypothesis()


def pytest_report_header(config: pytest.Config) -> list[str]:
    # only a run that asks for adapters gets header lines (a foreign project gets none)
    if not _requested(config):
        return []
    from wamcore.plugins import list_adapters

    try:
        chosen = set(selected_adapters(config))
    except pytest.UsageError:
        return []
    lines = []
    for info in list_adapters():
        if info.name in chosen:
            d = info.describe()
            lines.append(f"wamcore adapter: {d['name']} {d['version']} ({d['distribution']}), "
                         f"backbone {d['backbone_class']}, hidden size {d['hidden_size']}")
    return lines


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "contract_adapter_name" in metafunc.fixturenames:
        _require_hypothesis()
        names = selected_adapters(metafunc.config)
        metafunc.parametrize("contract_adapter_name", names, ids=names, scope="session")


@pytest.fixture(scope="session")
def contract_subject(contract_adapter_name: str, request: pytest.FixtureRequest):
    from wamcore.contract.clauses import ContractSubject
    from wamcore.plugins import get_adapter_class

    if contract_adapter_name not in _subjects:
        cls = get_adapter_class(contract_adapter_name)
        _subjects[contract_adapter_name] = ContractSubject(cls)
        wanted = any("-processes]" in item.nodeid for item in request.session.items)
        if wanted and not _subjects_started:  # clause 27's second process runs beside the other clauses
            from wamcore.contract.clauses.processes import prefetch

            _subjects_started.append(contract_adapter_name)
            prefetch(cls)
    return _subjects[contract_adapter_name]


@pytest.fixture
def contract_examples(request: pytest.FixtureRequest):
    from wamcore.contract.clauses import DEFAULT_EXAMPLES

    factor = request.config.getoption("--contract-examples")
    return lambda key: max(1, round(DEFAULT_EXAMPLES[key] * factor))


@pytest.fixture
def contract_record():
    def record(adapter: str, clause: str, values: dict) -> None:
        if values:
            _measurements.setdefault(adapter, {})[clause] = values
    return record


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if _subjects:  # also under -q, which hides the report header
        terminalreporter.write_line(f"wamcore contract: checked adapter(s) {', '.join(sorted(_subjects))}")
    if not _measurements:
        return
    terminalreporter.section("wamcore contract measurements")
    for adapter, clauses in sorted(_measurements.items()):
        for clause, values in clauses.items():
            shown = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())
            terminalreporter.write_line(f"{adapter:12s} {clause:24s} {shown}")
    path = config.getoption("--contract-report")
    if path:
        from wamcore.io import atomic_write_json

        atomic_write_json(path, _measurements)
