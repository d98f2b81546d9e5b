"""Simulation: pybullet and fast numpy worlds, LiDAR, scenarios and layouts, the sim service.

The RL task on top of it (state, reward, the Gymnasium env) is :mod:`services.task`.
"""
