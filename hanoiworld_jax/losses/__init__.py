"""Pure loss functions (device world): data to data, docstrings cite the paper equations.

World-model losses live in :mod:`hanoiworld_jax.losses.world_model`, actor-critic losses and
``lambda_return`` in :mod:`hanoiworld_jax.losses.actor_critic`; the JEPA encoder losses are
imported from :mod:`hanoiworld_jax.losses.jepa` directly. :class:`LossTerm` and the inputs
containers are the registries' extension point (:mod:`hanoiworld_jax.losses.extend`): user terms
as pure functions, passed to ``make_agent`` or ``make_head_step``.
"""

from hanoiworld_jax.losses.actor_critic import (
    ActorCriticLossInputs,
    ActorCriticLossScales,
    actor_critic_loss,
    actor_loss,
    critic_loss,
    lambda_return,
    make_actor_critic_losses,
    slow_critic_loss,
    update_return_scale,
)
from hanoiworld_jax.losses.extend import LossTerm
from hanoiworld_jax.losses.world_model import (
    WorldModelLossInputs,
    WorldModelLossScales,
    continuation_loss,
    dynamics_loss,
    kl_divergence,
    make_world_model_losses,
    representation_loss,
    reward_loss,
    symlog_mse,
    world_model_loss,
)

__all__ = [
    "ActorCriticLossInputs",
    "ActorCriticLossScales",
    "LossTerm",
    "WorldModelLossInputs",
    "WorldModelLossScales",
    "actor_critic_loss",
    "actor_loss",
    "continuation_loss",
    "critic_loss",
    "dynamics_loss",
    "kl_divergence",
    "lambda_return",
    "make_actor_critic_losses",
    "make_world_model_losses",
    "representation_loss",
    "reward_loss",
    "slow_critic_loss",
    "symlog_mse",
    "update_return_scale",
    "world_model_loss",
]
