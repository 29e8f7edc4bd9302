"""Pure loss functions (device world): data to data, docstrings cite the paper equations.

World-model losses live in :mod:`hanoiworld_jax.losses.world_model`, actor-critic losses and
``lambda_return`` in :mod:`hanoiworld_jax.losses.actor_critic`; the JEPA encoder losses are
imported from :mod:`hanoiworld_jax.losses.jepa` directly.
"""

from hanoiworld_jax.losses.actor_critic import (
    ActorCriticLossScales,
    actor_critic_loss,
    actor_loss,
    critic_loss,
    lambda_return,
    make_actor_critic_losses,
    slow_critic_loss,
    update_return_scale,
)
from hanoiworld_jax.losses.world_model import (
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
    "ActorCriticLossScales",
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
