"""The env families as rows of one table: where each adapter lives, where it steps, how its ids are
listed and how one of its envs is rendered.

``FAMILIES[name]`` is a ``Family``: the adapter class (imported when first
used, so that an optional library is needed only by its own envs), whether
its envs step on the host (the host collector) or inside the jitted scan,
whether its ids are reached as ``<name>:<id>``, the function that lists the
ids its library registers, and the function that renders one greedy
episode of one of its envs (``sottac_jax.runs.video``). The registry
(``sottac_jax.envs``) and the video writer read this table instead of
branching on prefixes or classes.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Callable


@dataclasses.dataclass(frozen=True)
class Family:
    """One env family (see the module docstring). ``adapter``, ``list_ids`` and ``renderer`` are
    ``"module:attribute"`` paths, resolved by ``load``."""

    name: str
    adapter: str
    package: str  # what to pip install when the adapter's import fails
    host: bool
    prefixed: bool  # its ids are reached as "<name>:<id>"
    example: str  # for the registry's help
    list_ids: str
    renderer: str | None  # (env, act, seed, max_steps) -> frames; None: it has none here

    def load(self, what: str = "adapter"):
        """The adapter class (``what="adapter"``), the id lister or the renderer, imported now."""
        path = getattr(self, what)
        if path is None:
            return None
        module, _, attr = path.partition(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ImportError as err:
            raise ImportError(f"{self.name} environments need the package(s) {self.package}: "
                              f"pip install {self.package} ({err})") from err

    def ids(self) -> list[str]:
        """The ids the family's library registers."""
        lister: Callable[[], list[str]] = self.load("list_ids")
        return list(lister())


FAMILIES: dict[str, Family] = {
    family.name: family for family in (
        Family("gymnax", "sottac_jax.envs.gymnax_env:GymnaxEnv", "gymnax", host=False, prefixed=True,
               example="any gymnax id, e.g. gymnax:Acrobot-v1", list_ids="sottac_jax.envs.gymnax_env:registered_ids",
               renderer="sottac_jax.envs.gymnax_env:render_episode"),
        Family("brax", "sottac_jax.envs.brax_env:BraxEnv", "brax mujoco-mjx", host=False, prefixed=True,
               example="any brax env, e.g. brax:ant", list_ids="sottac_jax.envs.brax_env:_brax_names",
               renderer="sottac_jax.envs.brax_env:render_episode"),
        Family("gymnasium", "sottac_jax.envs.gymnasium_env:GymnasiumEnv", "gymnasium[box2d]", host=True,
               prefixed=True, example="any gymnasium id, e.g. gymnasium:MountainCar-v0",
               list_ids="sottac_jax.envs.gymnasium_env:registered_ids",
               renderer="sottac_jax.envs.gymnasium_env:render_episode"),
        Family("native", "sottac_jax.envs.mujoco.brax_tasks.env:NativeEnv", "brax mujoco-mjx", host=True, prefixed=False,
               example="brax's reacher and humanoid on MuJoCo's C engine",
               list_ids="sottac_jax.envs.mujoco.brax_tasks:native_ids", renderer="sottac_jax.envs.mujoco.brax_tasks.env:render_episode"),
        Family("mujoco", "sottac_jax.envs.mujoco.env:MujocoEnv", "mujoco gymnasium[mujoco]", host=True,
               prefixed=False, example="Gymnasium's MuJoCo tasks on MuJoCo's C engine, e.g. Hopper-v5",
               list_ids="sottac_jax.envs.mujoco:task_ids", renderer="sottac_jax.envs.mujoco.env:render_episode"),
        # the same tasks on MJX, in the scan; an episode is drawn from a native replay of its policy
        Family("mujoco_mjx", "sottac_jax.envs.mujoco.mjx_env:MjxEnv", "mujoco-mjx gymnasium[mujoco]", host=False,
               prefixed=False, example="Gymnasium's MuJoCo tasks on MJX (--physics mjx)",
               list_ids="sottac_jax.envs.mujoco:mjx_ids", renderer=None),
    )
}

__all__ = ["FAMILIES", "Family"]
