"""Task registry: Playground DM Control Suite names -> environments, with the paper's per-task defaults.

Playground's own `dm_control_suite_params` checks the name `PendulumSwingUp` while the registry
spells it `PendulumSwingup`, so its Pendulum overrides silently never apply. Ours are keyed by
the registry's exact spelling and a test checks that every key is a real task.
"""

from __future__ import annotations

import functools
from typing import Any

from asabench.config import ConfigError

# Table 1 of the paper, environment-specific column.
TASK_DEFAULTS: dict[str, dict[str, Any]] = {
    "PendulumSwingup": {"action_repeat": 4, "num_updates_per_batch": 8},
    "FingerSpin": {"discounting": 0.95, "num_timesteps": 100_000_000},
    "CheetahRun": {},
}

PAPER_TASKS = tuple(TASK_DEFAULTS)


# The pinned Playground's DM Control names (a test checks each against its registry). Importing
# Playground to check a name costs ~6 s of MJX imports, which made `ls` and `show` slow; a name
# not here is still checked against the installed Playground, which may know more.
KNOWN_TASKS = ("AcrobotSwingup", "AcrobotSwingupSparse", "BallInCup", "CartpoleBalance", "CartpoleBalanceSparse",
               "CartpoleSwingup", "CartpoleSwingupSparse", "CheetahRun", "FingerSpin", "FingerTurnEasy",
               "FingerTurnHard", "FishSwim", "HopperHop", "HopperStand", "HumanoidRun", "HumanoidStand", "HumanoidWalk",
               "PendulumSwingup", "PointMass", "ReacherEasy", "ReacherHard", "SwimmerSwimmer6", "WalkerRun",
               "WalkerStand", "WalkerWalk")


@functools.cache
def available_tasks() -> tuple[str, ...]:
    from mujoco_playground._src import dm_control_suite

    return tuple(sorted(dm_control_suite.ALL_ENVS))


def check_task(name: str) -> None:
    if name in KNOWN_TASKS:
        return
    valid = available_tasks()
    if name not in valid:
        from asabench.hints import did_you_mean

        raise ConfigError(f"unknown task '{name}'{did_you_mean(name, valid)}; valid tasks: {', '.join(valid)}")


def task_defaults(name: str) -> dict[str, Any]:
    check_task(name)
    return dict(TASK_DEFAULTS.get(name, {}))


@functools.cache
def load_env(name: str, impl: str = "jax"):
    """The raw Playground environment (cached: building the MJX model costs seconds)."""
    from mujoco_playground._src import dm_control_suite

    check_task(name)
    if impl == "warp":
        import importlib.util

        import jax

        # Without this, MuJoCo Warp fails deep inside model loading with pages of warp logs.
        has_warp = importlib.util.find_spec("warp") is not None
        if not has_warp or jax.default_backend() != "gpu":
            raise ConfigError(f"impl='warp' needs warp-lang installed and a GPU (this machine: warp-lang "
                              f"{'present' if has_warp else 'missing'}, JAX backend {jax.default_backend()}); "
                              "train with impl=jax (--set impl=jax)")
    return dm_control_suite.load(name, config_overrides={"impl": impl})


def dims(name: str, impl: str = "jax") -> tuple[int, int]:
    """(observation size, action size) of a task."""
    env = load_env(name, impl)
    obs = env.observation_size
    if not isinstance(obs, int):
        raise ConfigError(f"task '{name}' has a structured observation {obs}; only flat observations are supported")
    return int(obs), int(env.action_size)
