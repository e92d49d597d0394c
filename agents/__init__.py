"""Agents: value networks, action values, beliefs and empathetic / non-empathetic policies."""

from .belief import (
    Belief,
    empathetic_estimate,
    log_prior,
    marginals,
    nonempathetic_estimate,
    update_log_belief,
)
from .hypotheses import (
    BETA_NAMES,
    BETAS,
    PAPER_HYPOTHESES,
    PRIOR_NAMES,
    HypothesisSet,
    beta_index,
    check_prior,
    hypothesis_set,
    prior,
)
from .policies import (
    CompleteInformationPolicy,
    EmpatheticPolicy,
    GamePolicy,
    NonEmpatheticPolicy,
    default_value_set,
)
from .protocols import ValueSet
from .q_values import DEFAULT_GRID, action_values

# The value networks need torch; they are imported on first use (PEP 562) so that `import agents`
# stays light for users who bring their own ValueSet.
_VALUE_NET_NAMES = ("ValueModel", "ValueModelSet", "load_value_model", "load_value_models", "seed_model_dir")


def __getattr__(name: str):
    if name in _VALUE_NET_NAMES:
        from . import value_net

        return getattr(value_net, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "BETAS",
    "BETA_NAMES",
    "DEFAULT_GRID",
    "PAPER_HYPOTHESES",
    "PRIOR_NAMES",
    "Belief",
    "CompleteInformationPolicy",
    "EmpatheticPolicy",
    "GamePolicy",
    "HypothesisSet",
    "NonEmpatheticPolicy",
    "ValueModel",
    "ValueModelSet",
    "ValueSet",
    "action_values",
    "beta_index",
    "check_prior",
    "default_value_set",
    "empathetic_estimate",
    "hypothesis_set",
    "load_value_model",
    "load_value_models",
    "log_prior",
    "marginals",
    "nonempathetic_estimate",
    "prior",
    "seed_model_dir",
    "update_log_belief",
]
