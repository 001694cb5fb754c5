"""sim_world: a headless pymunk warehouse where AMRs with LiDAR pick up and deliver tasks.

numpy + pymunk only (matplotlib/Pillow are imported lazily by :mod:`sim_world.render`).

    from sim_world import WarehouseEnv, WarehouseConfig
    env = WarehouseEnv(WarehouseConfig(layout="small", episode_steps=300))

The names below are imported when first used (PEP 562), so that a process that needs one
module (an agent reads only :mod:`sim_world.obs_layout`) does not load the world, pymunk and
scipy's solvers: 58 MB of a light agent's resident memory.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "make_allocator": "sim_world.allocators",
    "PhysicsConfig": "sim_world.config",
    "RewardConfig": "sim_world.config",
    "TaskConfig": "sim_world.config",
    "WarehouseConfig": "sim_world.config",
    "BatchedWarehouseEnv": "sim_world.env",
    "WarehouseEnv": "sim_world.env",
    "agent_name": "sim_world.env",
    "PRESETS": "sim_world.layout",
    "LayoutError": "sim_world.layout",
    "WarehouseLayout": "sim_world.layout",
    "load_layout": "sim_world.layout",
    "LidarConfig": "sim_world.lidar",
    "LAYOUT_VERSION": "sim_world.obs_layout",
    "ObservationLayout": "sim_world.obs_layout",
    "Warehouse": "sim_world.world",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> object:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    try:
        return importlib.import_module(f"{__name__}.{name}")  # a submodule: sim_world.world
    except ModuleNotFoundError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None


def __dir__() -> list[str]:
    return __all__
