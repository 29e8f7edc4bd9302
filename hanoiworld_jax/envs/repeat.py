"""The agent's env: a task with an action repeat, ``hanoiworld train --action-repeat K`` (host).

With ``K > 1`` the agent decides every K steps of the task (the driving tasks step at 5 Hz, so
K = 4 is one decision per 0.8 s): :class:`ActionRepeat` steps the task K times with the same
action, or fewer when the episode ends first, as DreamerV3 does on Atari (K = 4) and DMC
(K = 2). The scripted floors are unchanged by it (an always-X policy is the same episode under
any K), so its rows compare with theirs.

Why: on roundabout-fast one 0.2 s step of FASTER or SLOWER moves the ego by a few tenths of a
metre, under a pixel of its 64x64 frame, and the world model learns to ignore the action (the
report's one-step check: 1.01-1.02 on three quick runs; 1.76 with K = 4, README Current
results).

What the agent sees: the frame (or state vector) after the K-th step; ``reward`` the sum of the
K steps' rewards; ``info`` the last step's, except that the per-step sums evaluation adds up
over an episode (:data:`SUMMED_INFO`) are summed over the K steps, so an episode's totals are
the task's own, and ``info["task_steps"]`` says how many task steps the call took (evaluation's
episode length counts them). A HanoiWorld encoder that reads two-frame clips pairs the frames of
two decisions, K task steps apart (its bundle was trained on consecutive task steps).
"""

from __future__ import annotations

from typing import Any

import gymnasium

SUMMED_INFO = ("reward_paper", "reward_env", "progress")
"""Numeric ``info`` fields that evaluation sums over an episode's steps
(:func:`hanoiworld_jax.evaluation.run_episode`): summed over the repeated steps too."""


def check_action_repeat(value: Any, name: str = "action repeat") -> None:
    """ValueError unless ``value`` is an integer >= 1 (``name`` says which setting)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(
            f"{name} must be an integer >= 1 (task steps per agent decision; 1: every step), "
            f"got {value!r}"
        )


class ActionRepeat(gymnasium.Wrapper):
    """Steps the wrapped env ``repeat`` times per action (fewer if the episode ends).

    Args:
        env: any gymnasium env.
        repeat: task steps per agent step, >= 1 (1: the env unchanged, ``task_steps`` 1).

    Raises:
        ValueError: ``repeat`` not an integer >= 1.
    """

    def __init__(self, env: gymnasium.Env, repeat: int) -> None:
        check_action_repeat(repeat)
        super().__init__(env)
        self.repeat = repeat

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        total = 0.0
        sums = dict.fromkeys(SUMMED_INFO, 0.0)
        steps = 0
        terminated = truncated = False
        while steps < self.repeat and not (terminated or truncated):
            obs, reward, terminated, truncated, info = self.env.step(action)
            steps += 1
            total += float(reward)
            for key in SUMMED_INFO:
                if key in info:
                    sums[key] += float(info[key])
        info = dict(info)
        for key in SUMMED_INFO:
            if key in info:
                info[key] = sums[key]
        info["task_steps"] = steps
        return obs, total, terminated, truncated, info


def make_agent_env(
    task: str,
    *,
    reward: str = "paper",
    action: str = "discrete",
    render: bool = True,
    obs: str = "frames",
    action_repeat: int = 1,
) -> gymnasium.Env:
    """The env an agent of a run acts in: ``task`` (any ``--task``) with its observation mode
    and action repeat. Called as :func:`~hanoiworld_jax.envs.make_task_env` is, so that a
    ``functools.partial`` of it (picklable) is an env factory for the collector's workers and
    the evaluation harness.

    Args:
        obs: "frames" (64x64 RGB) or "kinematics" (the state-observation control: driving
            tasks only; the frame, drawn when ``render``, goes to ``info["frame"]``).
        action_repeat: task steps per agent step (:class:`ActionRepeat`); 1: no wrapper.
    """
    from hanoiworld_jax.envs.external import make_task_env
    from hanoiworld_jax.envs.tasks import make_env

    if obs == "kinematics":
        env = make_env(task, reward=reward, action=action, obs=obs, render=render)
    else:
        env = make_task_env(task, reward=reward, action=action, render=render)
    return env if action_repeat == 1 else ActionRepeat(env, action_repeat)
