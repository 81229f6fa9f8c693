"""The adapter contract, one function per clause, one module per family of clauses.

Each clause draws its inputs with hypothesis and raises :class:`ContractViolation` naming
the clause when the adapter breaks it. The same functions run in the shipped pytest suite
and in the repository's tests against deliberately broken adapters.

========================  ===========================================================
module                    clauses
========================  ===========================================================
``shapes``                1 shapes, 2 query_influence, 7 alignment, 13 query_parameters, 24 attention_layout,
                          26 image_size
``batch``                 3 batch_independence, 8 bad_input, 12 caller_batch
``instruction``           5 vocabulary_safety, 11 instruction, 23 tokenizer_unchanged
``views``                 10 view_masks, 22 container_order
``gradients``             4 determinism_gradients, 9 training_smoke, 18 freeze_groups
``dtype``                 14 dtype, 15 truncation
``persistence``           6 save_reload, 16 pretrained
``reference``             17 reference_inputs, 20 model_inputs
``hidden_state``          19 no_hidden_state, 21 resources
``concurrency``           25 concurrency
``processes``             27 processes
========================  ===========================================================
"""

from __future__ import annotations

from typing import Any

from wamcore.contract.clauses._base import (
    CLAUSES,
    Clause,
    ContractSubject,
    ContractViolation,
    _drawn,
    _running,
    _violate,
    _wrap,
    defaults_changed,
    restore_defaults,
    torch_defaults,
)
from wamcore.contract.clauses.concurrency import check_concurrency
from wamcore.contract.clauses.processes import check_processes
from wamcore.contract.clauses.batch import check_bad_input, check_batch_independence, check_caller_batch
from wamcore.contract.clauses.dtype import check_dtype, check_truncation
from wamcore.contract.clauses.gradients import check_determinism_and_gradients, check_freeze_groups, check_training_smoke
from wamcore.contract.clauses.hidden_state import check_no_hidden_state, check_resources
from wamcore.contract.clauses.instruction import check_instruction, check_tokenizer_unchanged, check_vocabulary_safety
from wamcore.contract.clauses.persistence import check_pretrained, check_save_reload
from wamcore.contract.clauses.reference import check_model_inputs, check_reference_inputs
from wamcore.contract.clauses.shapes import (
    check_alignment,
    check_attention_layout,
    check_image_size,
    check_query_influence,
    check_query_parameters,
    check_shapes,
)
from wamcore.contract.clauses.views import check_container_order, check_view_masks

CLAUSES.update({
    c.key: c
    for c in [
        Clause(1, "shapes", "output shapes, dtypes and query slices", check_shapes),
        Clause(2, "query_influence", "query embeddings, image and instruction change the query states", check_query_influence),
        Clause(3, "batch_independence", "batch independence", check_batch_independence),
        Clause(4, "determinism_gradients", "determinism and freeze-respecting gradients", check_determinism_and_gradients),
        Clause(5, "vocabulary_safety", "vocabulary safety", check_vocabulary_safety),
        Clause(6, "save_reload", "save and reload", check_save_reload),
        Clause(7, "alignment", "hidden-size alignment", check_alignment),
        Clause(8, "bad_input", "clear errors on bad input", check_bad_input),
        Clause(9, "training_smoke", "training loss decreases", check_training_smoke),
        Clause(10, "view_masks", "view masks are honoured and each present view matters", check_view_masks),
        Clause(11, "instruction", "the whole instruction matters, over-limit and control-token text", check_instruction),
        Clause(12, "caller_batch", "the caller's batch is never modified", check_caller_batch),
        Clause(13, "query_parameters", "two independent query-group parameters", check_query_parameters),
        Clause(14, "dtype", "the spec's dtype is honoured", check_dtype),
        Clause(15, "truncation", "num_language_layers truncates the model", check_truncation),
        Clause(16, "pretrained", "the from_pretrained and weights='random' paths", check_pretrained),
        Clause(17, "reference_inputs", "prepared inputs match the checkpoint's own processor", check_reference_inputs),
        Clause(18, "freeze_groups", "every parameter in exactly one freeze group", check_freeze_groups),
        Clause(19, "no_hidden_state", "no hidden state, global random state untouched", check_no_hidden_state),
        Clause(20, "model_inputs", "what reaches the model matches the model's own input construction",
               check_model_inputs),
        Clause(21, "resources", "hooks, reachable tensors and live memory do not grow with calls", check_resources),
        Clause(22, "container_order", "the caller's dict order of views and masks does not matter",
               check_container_order),
        Clause(23, "tokenizer_unchanged", "the adapter's tokenizer is the same after every call",
               check_tokenizer_unchanged),
        Clause(24, "attention_layout", "queries see every real token before them, nothing sees the queries",
               check_attention_layout),
        Clause(25, "concurrency", "two forwards at once on one adapter each get their own result",
               check_concurrency),
        Clause(26, "image_size", "backbone.image_size sets the image budget", check_image_size),
        Clause(27, "processes", "a second process with another string-hash seed prepares the same inputs",
               check_processes),
    ]
})

#: examples each clause draws by default (forward passes are the cost)
DEFAULT_EXAMPLES = {"shapes": 8, "query_influence": 4, "batch_independence": 6, "determinism_gradients": 4,
                    "vocabulary_safety": 1, "save_reload": 1, "alignment": 4, "bad_input": 1, "training_smoke": 1,
                    "view_masks": 4, "instruction": 3, "caller_batch": 4, "query_parameters": 3, "dtype": 2,
                    "truncation": 1, "pretrained": 1, "reference_inputs": 4, "freeze_groups": 1,
                    "no_hidden_state": 2, "model_inputs": 3,
                    "resources": 3, "container_order": 3, "tokenizer_unchanged": 1, "attention_layout": 2,
                    "concurrency": 2, "image_size": 3,
                    "processes": 1}


def _find_violation(exc: BaseException, depth: int = 0) -> ContractViolation | None:
    if isinstance(exc, ContractViolation):
        return exc
    if depth > 5:
        return None
    for inner in [*getattr(exc, "exceptions", ()), exc.__cause__, exc.__context__]:
        if inner is not None and (found := _find_violation(inner, depth + 1)) is not None:
            return found
    return None


def run_clause(key: str, subject: ContractSubject, examples: int | None = None) -> dict[str, Any]:
    """Run one clause; every failure, an error inside the adapter included, is a
    ContractViolation naming it. The result includes ``examples``: the inputs drawn."""
    clause = CLAUSES[key]
    _running.append(key)
    _drawn[0] = 0
    # torch's process-wide settings, around every clause: an adapter that changes one once
    # (the thread count on its first no_grad forward) is seen in whichever clause runs first
    defaults = torch_defaults()
    try:
        values = clause.check(subject, examples or DEFAULT_EXAMPLES[key])
        moved = defaults_changed(defaults)
        if moved:
            raise _violate(key, f"torch's global settings changed while the clause ran the adapter ({moved}): set "
                           "dtypes, threads and modes on the model or restore them (torch.no_grad() as a context, "
                           "never torch.set_num_threads / set_grad_enabled / set_default_dtype process-wide)")
    except ContractViolation as exc:
        if exc.clause.key != key:  # raised by a helper clause run inside this one
            raise _violate(key, str(exc)) from exc
        raise
    except Exception as exc:
        # hypothesis reports a failure that does not repeat (a stateful adapter) as Flaky,
        # with the violation inside; report the violation itself
        inner = _find_violation(exc)
        if inner is not None:
            raise _violate(key, f"{inner.args[0].split('violated: ', 1)[-1]} (the failure did not repeat when "
                           "the example ran again: the adapter keeps state between forwards)") from exc
        raise _wrap(exc, "the adapter") from exc
    finally:
        _running.pop()
        restore_defaults(defaults)
    return {**(values or {}), "examples": max(_drawn[0], 1)}


__all__ = ["CLAUSES", "Clause", "ContractSubject", "ContractViolation", "run_clause"]
