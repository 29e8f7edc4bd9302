"""Driving environments, the paper's reward shaping and scripted policies. Host code.

Importing this package sets ``SDL_VIDEODRIVER=offscreen`` (before pygame is imported) so that
highway-env can draw frames headless (see :mod:`hanoiworld_jax.envs.render`), and registers the
gymnasium ids ``hanoiworld/<task>`` (see :mod:`hanoiworld_jax.envs.tasks`) and the known-answer
toy tasks ``hanoiworld/bandit`` and ``hanoiworld/delayed`` (:mod:`hanoiworld_jax.envs.toy`), so
that ``gymnasium.make("hanoiworld_jax.envs:hanoiworld/highway-fast")`` works without an import.
:func:`resolve_task` (:mod:`hanoiworld_jax.envs.external`) turns a ``--task`` (a driving task, a
gymnasium id or ``package.module:callable``) into a checked :class:`TaskRef`.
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
    action_names,
    get_task,
    gymnasium_id,
    make_env,
    register_envs,
)
from hanoiworld_jax.envs.toy import (  # noqa: E402
    TOY_TASKS,
    ContextualBandit,
    DelayedConsequence,
    register_toy_envs,
)

register_envs()
register_toy_envs()

from hanoiworld_jax.envs.external import (  # noqa: E402
    TaskRef,
    make_task_env,
    resolve_task,
)
from hanoiworld_jax.envs.repeat import ActionRepeat, make_agent_env  # noqa: E402

__all__ = [
    "ACTION_NAMES",
    "action_names",
    "ActionRepeat",
    "HIGHWAY_REWARD",
    "MERGE_REWARD",
    "ROUNDABOUT_REWARD",
    "SCRIPTED_POLICIES",
    "TASKS",
    "TERM_NAMES",
    "TOY_TASKS",
    "ContextualBandit",
    "DelayedConsequence",
    "DrivingEnv",
    "EpisodeEnd",
    "FrameRenderer",
    "RenderSpec",
    "RewardParams",
    "ScriptedPolicy",
    "TaskRef",
    "TaskSpec",
    "ensure_offscreen_video",
    "get_task",
    "gymnasium_id",
    "make_agent_env",
    "make_env",
    "make_scripted_policy",
    "make_task_env",
    "paper_reward",
    "register_envs",
    "register_toy_envs",
    "resolve_task",
]
