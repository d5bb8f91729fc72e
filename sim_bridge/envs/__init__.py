"""Gymnasium environments of the thesis chapters; importing this module registers them:

- ``counterdrone/Navigation-v0`` (Chapter IV, default scenario ``thesis/ch4-nav-1drones``)
- ``counterdrone/Counter2D-v0`` (Chapter V / VII-2D, default ``thesis/ch5-baseline``)
- ``counterdrone/Counter3D-v0`` (Chapter VI / VII-3D, default ``thesis/ch6-model1``)

``gymnasium.make(id, scenario="thesis/ch6-model2", max_steps=100, ...)``: any ``EnvConfig``
field overrides the scenario's ``[env]`` table.
"""

from gymnasium.envs.registration import register, registry

from sim_bridge.envs.core import EnvConfig
from sim_bridge.envs.thesis import Counter2DEnv, Counter3DEnv, NavigationEnv

ENV_IDS = {
    "counterdrone/Navigation-v0": "sim_bridge.envs.thesis:NavigationEnv",
    "counterdrone/Counter2D-v0": "sim_bridge.envs.thesis:Counter2DEnv",
    "counterdrone/Counter3D-v0": "sim_bridge.envs.thesis:Counter3DEnv",
}
KIND_TO_ID = {"navigation": "counterdrone/Navigation-v0", "counter2d": "counterdrone/Counter2D-v0",
              "counter3d": "counterdrone/Counter3D-v0"}

for _id, _entry in ENV_IDS.items():
    if _id not in registry:
        register(id=_id, entry_point=_entry, disable_env_checker=False)

__all__ = ["ENV_IDS", "KIND_TO_ID", "Counter2DEnv", "Counter3DEnv", "EnvConfig", "NavigationEnv"]
