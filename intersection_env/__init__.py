"""The uncontrolled-intersection game: constants, dynamics, rewards (and the env built on them)."""

from .dynamics import make_state, state_derivative, state_view, step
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

__all__ = [
    "DEFAULT_PARAMS",
    "LAMBDA_VALUES",
    "THETA_PAIRS",
    "THETA_VALUES",
    "GameParams",
    "car_distance",
    "collision_gradient",
    "collision_hessian",
    "collision_term",
    "make_state",
    "physical_collision",
    "running_reward",
    "state_derivative",
    "state_view",
    "step",
    "terminal_reward",
    "terminal_reward_gradient",
    "theta_pair",
    "theta_pair_name",
]
