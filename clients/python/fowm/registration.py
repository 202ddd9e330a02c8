"""Every fowm task as a gymnasium id: `gymnasium.make("fowm/XarmPush-v0", obs="rgb")`."""

from __future__ import annotations

import re

import gymnasium as gym

from ._wire import EPISODE_STEPS, TASKS

# TASKS: the tasks every fowm-server hosts; EPISODE_STEPS: env steps per episode of each task
# with the default options (the xArm tasks' 50, the hopper's 1000; the real tasks' default robot
# config), the registration's limit, so `env.spec.max_episode_steps` is right. Both come from the
# Rust side.


def gym_id(task: str) -> str:
    """`xarm/push-sphere-bright` → `fowm/XarmPushSphereBright-v0`."""
    return "fowm/" + "".join(part.capitalize() for part in re.split(r"[/_-]", task)) + "-v0"


def register_all() -> None:
    """Registers each task (idempotent); kwargs of `gymnasium.make` go to `fowm.make`."""
    for task in TASKS:
        if gym_id(task) not in gym.registry:
            gym.register(
                id=gym_id(task),
                entry_point="fowm.env:make",
                vector_entry_point="fowm.vector:make_vec",
                kwargs={"task": task},
                max_episode_steps=EPISODE_STEPS[task],
                disable_env_checker=False,
            )
