"""A harness self-check: an oracle whose privileged extractor teleports the goal object.

It moves real simulator state (the object's free joint), so the task's own goal predicate
decides success. ``make_teleport_policy(at_step=k)``: at policy step ``k`` the goal object
of an ``(In object container_region)`` goal (every libero_object task) is placed 5 cm above
the container and released; the episode must then succeed on the next simulator step,
i.e. with ``steps == k + 1``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from wamcore.eval.policies import ZeroPolicy

DROP_HEIGHT_M = 0.05


def teleport_goal_object(env, context: dict[str, Any], at_step: int = 0) -> dict[str, Any]:
    """Privileged extractor: teleport when ``context["step"] == at_step``; reports what it did.

    ``env`` is LIBERO's ``OffScreenRenderEnv``; ``env.env`` is the robosuite problem env.
    """
    env = env.env
    goals = env.parsed_problem["goal_state"]
    ins = [g for g in goals if g[0].lower() == "in"]
    if len(ins) != 1 or len(goals) != 1:
        raise ValueError(f"teleport self-check needs a single (In object region) goal, this task has {goals}")
    _, obj_name, region = ins[0]
    container = next((name for name in env.objects_dict if region.startswith(name + "_")), None)
    if container is None:
        raise ValueError(f"teleport self-check: region {region!r} belongs to no object of {sorted(env.objects_dict)}")
    teleported = False
    if context["step"] == at_step:
        sim = env.sim
        target = sim.data.body_xpos[env.obj_body_id[container]] + np.array([0.0, 0.0, DROP_HEIGHT_M])
        joint = env.objects_dict[obj_name].joints[-1]
        qpos_addr = sim.model.get_joint_qpos_addr(joint)[0]
        qvel_addr = sim.model.get_joint_qvel_addr(joint)[0]
        sim.data.qpos[qpos_addr : qpos_addr + 3] = target
        sim.data.qpos[qpos_addr + 3 : qpos_addr + 7] = [1.0, 0.0, 0.0, 0.0]
        sim.data.qvel[qvel_addr : qvel_addr + 6] = 0.0
        sim.forward()
        teleported = True
    return {"object": obj_name, "container": container, "teleported": teleported}


class TeleportPolicy(ZeroPolicy):
    def __init__(self, at_step: int, horizon: int = 8):
        super().__init__(horizon)
        self.at_step = at_step

    def metadata(self) -> dict[str, Any]:
        return {**super().metadata(), "name": "teleport-selfcheck",
                "privileged_extractor": "wamcore.eval.selfcheck:teleport_goal_object",
                "privileged_extractor_kwargs": {"at_step": self.at_step}}


def make_teleport_policy(at_step: int = 0) -> TeleportPolicy:
    return TeleportPolicy(at_step)
