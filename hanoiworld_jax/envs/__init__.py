"""Driving environments, the paper's reward shaping and scripted policies. Host code.

Importing this package sets ``SDL_VIDEODRIVER=offscreen`` (before pygame is imported) so that
highway-env can draw frames headless (see :mod:`hanoiworld_jax.envs.render`), and registers the
gymnasium ids ``hanoiworld/<task>`` (see :mod:`hanoiworld_jax.envs.tasks`), so that
``gymnasium.make("hanoiworld_jax.envs:hanoiworld/highway-fast")`` works without an import.
"""

from hanoiworld_jax.envs.render import ensure_offscreen_video

ensure_offscreen_video()

from hanoiworld_jax.envs.render import FrameRenderer, RenderSpec  # noqa: E402
from hanoiworld_jax.envs.reward import (  # noqa: E402
    HIGHWAY_REWARD,
    MERGE_REWARD,
    ROUNDABOUT_REWARD,
    TERM_NAMES,
    RewardParams,
    paper_reward,
)
from hanoiworld_jax.envs.scripted import (  # noqa: E402
    SCRIPTED_POLICIES,
    ScriptedPolicy,
    make_scripted_policy,
)
from hanoiworld_jax.envs.tasks import (  # noqa: E402
    ACTION_NAMES,
    TASKS,
    DrivingEnv,
    EpisodeEnd,
    TaskSpec,
    get_task,
    gymnasium_id,
    make_env,
    register_envs,
)

register_envs()

__all__ = [
    "ACTION_NAMES",
    "HIGHWAY_REWARD",
    "MERGE_REWARD",
    "ROUNDABOUT_REWARD",
    "SCRIPTED_POLICIES",
    "TASKS",
    "TERM_NAMES",
    "DrivingEnv",
    "EpisodeEnd",
    "FrameRenderer",
    "RenderSpec",
    "RewardParams",
    "ScriptedPolicy",
    "TaskSpec",
    "ensure_offscreen_video",
    "get_task",
    "gymnasium_id",
    "make_env",
    "make_scripted_policy",
    "paper_reward",
    "register_envs",
]
