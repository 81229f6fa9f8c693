"""Scripted LIBERO experts that act from privileged simulator state."""

from wamcore.experts.policy import ScriptedExpert, UnsupportedTask, make_expert_policy, plan_task

__all__ = ["ScriptedExpert", "UnsupportedTask", "make_expert_policy", "plan_task"]
