"""The two Gymnasium environments; registered on ``import sb3_comtraq``."""

from sb3_comtraq.envs.comtraq import ComTraQEnv
from sb3_comtraq.envs.full import ComTraQFullEnv

__all__ = ["ComTraQEnv", "ComTraQFullEnv"]
