"""The uncontrolled-intersection game: constants, dynamics, rewards (and the env built on them).

Importing the package registers the environment in PettingZoo's registries (1.27+) as
``intersection_env/UncontrolledIntersection-v0`` (both "parallel" and "aec").
"""

import pettingzoo as _pettingzoo

from .dynamics import make_state, state_view
from .environment import ENV_ID, IntersectionParallelEnv, env, parallel_env, raw_env
from .game import transition
from .params import DEFAULT_PARAMS, LAMBDA_VALUES, THETA_PAIRS, THETA_VALUES, GameParams, theta_pair, theta_pair_name
from .rewards import (
    car_distance,
    collision_gradient,
    collision_hessian,
    collision_term,
    physical_collision,
    running_reward,
    terminal_reward,
    terminal_reward_gradient,
)
from .single_agent import SingleCarEnv
from .theta_draw import ThetaDistribution, theta_distribution
from .vector import VectorIntersectionEnv

__all__ = [
    "DEFAULT_PARAMS",
    "ENV_ID",
    "LAMBDA_VALUES",
    "THETA_PAIRS",
    "THETA_VALUES",
    "GameParams",
    "IntersectionParallelEnv",
    "SingleCarEnv",
    "ThetaDistribution",
    "VectorIntersectionEnv",
    "car_distance",
    "collision_gradient",
    "collision_hessian",
    "collision_term",
    "env",
    "make_state",
    "parallel_env",
    "physical_collision",
    "raw_env",
    "running_reward",
    "state_view",
    "terminal_reward",
    "terminal_reward_gradient",
    "theta_distribution",
    "theta_pair",
    "theta_pair_name",
    "transition",
]

if hasattr(_pettingzoo, "register"):  # the registry exists from PettingZoo 1.27 on
    _pettingzoo.register("parallel", ENV_ID, entry_point="intersection_env.environment:parallel_env")
    _pettingzoo.register("aec", ENV_ID, entry_point="intersection_env.environment:env")
