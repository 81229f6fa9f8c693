"""LIBERO closed-loop evaluation: eval spec, parallel simulator workers, results and paired statistics."""

from wamcore.eval.spec import EvalSpec, SuiteSpec, get_preset, load_spec, paper_spec, smoke_spec

__all__ = ["EvalSpec", "SuiteSpec", "get_preset", "load_spec", "paper_spec", "smoke_spec", "run_eval",
           "compare_folders", "mcnemar_exact"]


def __getattr__(name):  # keep `import wamcore.eval` light
    if name == "run_eval":
        from wamcore.eval.runner import run_eval

        return run_eval
    if name in ("compare_folders", "mcnemar_exact"):
        from wamcore.eval import stats

        return getattr(stats, name)
    raise AttributeError(name)
