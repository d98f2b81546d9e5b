"""The RL task above the simulator: the policy's state, the reward, the Gymnasium envs.

- :mod:`services.task.observation`: the 41-value state, the method's reward terms, TaskConfig;
- :mod:`services.task.env`: ``swervenav/Nav-v0`` (one robot, fast or pybullet backend) and
  the action-to-wheels mapping through the fuzzy controller;
- :mod:`services.task.vector`: the vectorised fast env the SAC trainer steps, with its
  random-layout pools and A* routes.

Importing this package registers ``swervenav/Nav-v0`` with Gymnasium.
"""

import gymnasium as _gym

if "swervenav/Nav-v0" not in _gym.registry:
    _gym.register(id="swervenav/Nav-v0", entry_point="services.task.env:NavEnv")
