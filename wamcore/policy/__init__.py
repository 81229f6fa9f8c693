"""The world-action policy: config, model, runtime (``LearnedPolicy``). Loading one from a
checkpoint or an export is :func:`wamcore.export.loader.load_policy`."""


def __getattr__(name: str):
    # lazy, so importing the config does not build the whole model stack
    if name == "LearnedPolicy":
        from wamcore.policy import runtime

        return runtime.LearnedPolicy
    if name == "load_policy":  # moved up to wamcore.export.loader; the old name warns
        import warnings

        from wamcore.deprecation import WamcoreDeprecationWarning
        from wamcore.export import loader

        warnings.warn("wamcore.policy.load_policy is deprecated, it is now wamcore.export.loader.load_policy",
                      WamcoreDeprecationWarning, stacklevel=2)
        return loader.load_policy
    raise AttributeError(f"module 'wamcore.policy' has no attribute {name!r}")
