"""Runs the shipped contract suite: ``pytest contract_tests --adapter NAME`` (or ``all``)."""

from wamcore.contract.test_contract import test_adapter_contract  # noqa: F401
