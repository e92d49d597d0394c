"""Agents: value networks, action values, beliefs and empathetic / non-empathetic policies."""

from .belief import (
    Belief,
    empathetic_estimate,
    log_prior,
    marginals,
    nonempathetic_estimate,
    update_log_belief,
)
from .hypotheses import BETA_NAMES, BETAS, PRIOR_NAMES, beta_index, check_prior, prior
from .policies import (
    CompleteInformationPolicy,
    EmpatheticPolicy,
    GamePolicy,
    NonEmpatheticPolicy,
    default_value_set,
)
from .protocols import ValueSet
from .q_values import DEFAULT_GRID, action_values

__all__ = [
    "BETAS",
    "BETA_NAMES",
    "DEFAULT_GRID",
    "PRIOR_NAMES",
    "Belief",
    "CompleteInformationPolicy",
    "EmpatheticPolicy",
    "GamePolicy",
    "NonEmpatheticPolicy",
    "ValueSet",
    "action_values",
    "beta_index",
    "check_prior",
    "default_value_set",
    "empathetic_estimate",
    "log_prior",
    "marginals",
    "nonempathetic_estimate",
    "prior",
    "update_log_belief",
]
