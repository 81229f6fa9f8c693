"""Moved: the recipe orchestrates recording, training and evaluation, so it lives in
:mod:`wamcore.learn.recipe` now. This name still imports, with a warning."""

import warnings

from wamcore.deprecation import WamcoreDeprecationWarning
from wamcore.learn.recipe import *  # noqa: F401,F403
from wamcore.learn.recipe import STEPS, SIZES, RecipeSize, eval_spec, load_size, plot_success_vs_steps, record_spec, \
    run_config, run_recipe  # noqa: F401

warnings.warn("wamcore.train.recipe is deprecated, it is now wamcore.learn.recipe", WamcoreDeprecationWarning,
              stacklevel=2)
