"""The game process: the collision-avoidance world, its pictures and the Gymnasium environment.

Importing this package registers ``CollisionAvoidance-v0`` with Gymnasium. It imports neither torch
nor (until pixels or a render are asked for) pygame.
"""

import gymnasium as gym

ENV_ID = "CollisionAvoidance-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="game.env:CollisionAvoidanceEnv")
