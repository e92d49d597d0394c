"""Value networks V̂(x, t; θ) of both cars, one per θ pair, and the shipped models.

Architecture (:mod:`agents.value_net.architecture`), bounded by construction and with one penalty head per
equilibrium branch (b = 1: car 1 reaches the zone first, b = 2: car 2 first)::

    V̂ = V_free − (1 − p1)(1 − p2) · [w · P^(1) + (1 − w) · P^(2)],   w = σ((S_2 − S_1) / branch_width),
    P_i^(b) = s_V,i · softplus(v_shift,i + f_b,i(z(x, t))),          S_b = Σᵢ P_i^(b)

- ``V_free`` is the clipped solo optimum of each car, :func:`intersection_env.game.free_value` (the same formula on
  tensors and arrays). Every penalty is ≥ 0 in floating point, so V̂ᵢ ≤ V_free,i holds exactly at every state, as
  it does for every equilibrium value (the collision term only subtracts).
- pᵢ = σ(γ(dᵢ − zone_exit)), "car i has passed the intersection zone", on **physical** positions, with the
  collision term's own sharpness γ: once either car is through, the collision term is zero for the rest of the
  game, and V̂ = V_free exactly there.
- ``f`` is one tanh MLP ``fc11-(fc{hidden}-tanh)×depth-fc4`` on z: the state and time normalised by buffers stored
  in the model, the four zone sigmoids σ(γ(dᵢ − zone_entry(θᵢ))) and σ(γ(dᵢ − zone_exit)) of physical positions,
  and two gap features (d1 − d2, and the gap of constant-speed times to the zone exit).
- The head with the smaller social penalty (the larger V̂1 + V̂2) is taken, the data set's own rule for choosing
  between equilibria, softly: each branch is smooth, and V̂ jumps where they cross, as the equilibrium value does
  at the "who goes first" switch.
- ``branched_mirror`` (θ1 = θ2): branch 2 is branch 1 at the swapped state with the cars swapped, so the network
  is exactly swap-symmetric; a swap twin (``ArchConfig.swapped``, :func:`swap_twin`) is the mirror pair's network
  read with the cars swapped.

Files and the numpy-callable model of one θ pair: :mod:`agents.value_net.io`; all θ pairs in one batched call:
:mod:`agents.value_net.value_set`; one network for every θ pair, θ as two more inputs:
:mod:`agents.value_net.conditioned`.
"""

from agents.value_net.architecture import (
    ARCH_PRESETS,
    FIXED_ARCH,
    SOFTPLUS_FLOOR,
    ArchConfig,
    Normalisation,
    NumpyOps,
    TorchOps,
    ValueNetwork,
    model_buffers,
    stacked_forward,
)
from agents.value_net.conditioned import (
    CONDITIONED_VALUE_FILE,
    ConditionedValueSet,
    load_conditioned_value_model,
    load_conditioned_value_network,
    save_conditioned_value_network,
)
from agents.value_net.io import (
    FORMAT_NAME,
    FORMAT_VERSION,
    MODEL_DIR,
    ValueModel,
    load_value_model,
    model_path,
    seed_model_dir,
    swap_twin,
    weights_digest,
)
from agents.value_net.value_set import ModelStack, ValueModelSet, load_value_models

__all__ = [
    "ARCH_PRESETS",
    "CONDITIONED_VALUE_FILE",
    "FIXED_ARCH",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MODEL_DIR",
    "SOFTPLUS_FLOOR",
    "ArchConfig",
    "ConditionedValueSet",
    "ModelStack",
    "Normalisation",
    "NumpyOps",
    "TorchOps",
    "ValueModel",
    "ValueModelSet",
    "ValueNetwork",
    "load_conditioned_value_model",
    "load_conditioned_value_network",
    "load_value_model",
    "load_value_models",
    "model_buffers",
    "model_path",
    "save_conditioned_value_network",
    "seed_model_dir",
    "stacked_forward",
    "swap_twin",
    "weights_digest",
]
