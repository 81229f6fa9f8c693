"""The world-action policy: config, model, runtime (``load_policy``)."""


def __getattr__(name: str):
    # lazy, so importing the config does not build the whole model stack
    if name in ("load_policy", "LearnedPolicy"):
        from wamcore.policy import runtime

        return getattr(runtime, name)
    raise AttributeError(f"module 'wamcore.policy' has no attribute {name!r}")
