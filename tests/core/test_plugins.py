"""Plugin discovery through real entry points, the switch-off variable and broken plugins."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from wamcore.plugins import UnknownAdapterError, get_adapter_class, hookimpl, pm
from wamcore.plugins.hookspecs import register_adapters

FIRST_PARTY = {"qwen3vl", "qwen35", "minicpmv"}


def _adapters_json(env_extra: dict, pythonpath: str | None = None) -> dict:
    env = {**os.environ, **env_extra}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-m", "wamcore.cli.main", "adapters", "--json"],
        capture_output=True, text=True, env=env, check=True,
    )
    return json.loads(out.stdout)


def test_first_party_adapters_are_discovered_with_their_metadata():
    got = {a["name"]: a for a in _adapters_json({})["adapters"]}
    assert FIRST_PARTY <= set(got)
    assert got["qwen35"]["backbone_class"] == "Qwen3_5Model"
    assert got["qwen35"]["distribution"] == "wamcore-qwen35"
    assert got["qwen35"]["hidden_size"] == 1024
    assert got["qwen3vl"]["hidden_size"] == 2048
    assert got["minicpmv"]["hidden_size"] == 1024
    assert "main" in got["minicpmv"]["views"]


def test_environment_variable_restricts_loaded_plugins():
    got = _adapters_json({"WAMCORE_ADAPTERS": "qwen35"})
    assert [a["name"] for a in got["adapters"]] == ["qwen35"]
    assert _adapters_json({"WAMCORE_ADAPTERS": ""})["adapters"] == []


def _broken_plugin(tmp_path: Path) -> str:
    """A real installed distribution whose entry point module raises on import."""
    (tmp_path / "wamcore_broken_demo.py").write_text("raise ImportError('this plugin is broken on purpose')\n")
    dist = tmp_path / "wamcore_broken_demo-0.0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: wamcore-broken-demo\nVersion: 0.0.1\n")
    (dist / "entry_points.txt").write_text("[wamcore.adapters]\nbroken = wamcore_broken_demo\n")
    return str(tmp_path)


def test_broken_plugin_is_reported_by_name_and_others_still_load(tmp_path):
    got = _adapters_json({}, pythonpath=_broken_plugin(tmp_path))
    assert FIRST_PARTY <= {a["name"] for a in got["adapters"]}
    (failure,) = got["failures"]
    assert failure["entry_point"] == "broken"
    assert failure["distribution"] == "wamcore-broken-demo"
    assert "broken on purpose" in failure["error"]


def test_broken_plugin_can_be_switched_off(tmp_path):
    got = _adapters_json({"WAMCORE_ADAPTERS": "qwen35,minicpmv"}, pythonpath=_broken_plugin(tmp_path))
    assert got["failures"] == []
    assert {a["name"] for a in got["adapters"]} == {"qwen35", "minicpmv"}


def test_unknown_adapter_lists_installed_and_names_the_extra():
    with pytest.raises(UnknownAdapterError, match=r"unknown adapter 'nope'; installed adapters: .*qwen35"):
        get_adapter_class("nope")
    env = {**os.environ, "WAMCORE_ADAPTERS": "qwen35"}
    code = textwrap.dedent("""
        from wamcore.plugins import get_adapter_class
        try:
            get_adapter_class('minicpmv')
        except LookupError as e:
            print(e)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert "pip install 'wamcore[minicpmv]'" in out and "installed adapters: qwen35" in out


def test_in_process_plugin_registers_through_the_hook():
    from wamcore_qwen35.adapter import Qwen35Adapter

    class Renamed(Qwen35Adapter):
        name = "qwen35-renamed"

    class Plugin:
        @hookimpl
        def register_adapters(self, register):
            register(Renamed)

    plugin = Plugin()
    pm.register(plugin, name="renamed-test-plugin")
    try:
        assert get_adapter_class("qwen35-renamed") is Renamed
    finally:
        pm.unregister(plugin)


def test_registering_a_non_adapter_is_an_error():
    class Plugin:
        @hookimpl
        def register_adapters(self, register):
            register(object)

    plugin = Plugin()
    pm.register(plugin, name="bad-test-plugin")
    try:
        with pytest.warns(UserWarning, match="not a BackboneAdapter subclass"):
            with pytest.raises(UnknownAdapterError):
                get_adapter_class("object")
    finally:
        pm.unregister(plugin)


def test_hookspec_is_documented():
    assert register_adapters.__doc__ and "register(" in register_adapters.__doc__
