"""Simulation: pybullet and fast numpy worlds, scenarios, the Gymnasium env.

Importing this package registers ``swervenav/Nav-v0`` with Gymnasium.
"""

import gymnasium as _gym

if "swervenav/Nav-v0" not in _gym.registry:
    _gym.register(id="swervenav/Nav-v0", entry_point="services.sim.env:NavEnv")
