"""The adapter contract suite, shipped inside the package (like ``zarr.testing``).

Run it against any installed adapter: ``pytest --pyargs wamcore.contract --adapter NAME``.
"""

from wamcore.contract.clauses import CLAUSES, Clause, ContractSubject, ContractViolation, run_clause

__all__ = ["CLAUSES", "Clause", "ContractSubject", "ContractViolation", "run_clause"]
