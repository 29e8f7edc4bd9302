"""Known-answer toy tasks: tiny gymnasium envs whose optimal return is known. Host code.

They check that an agent learns at all, in a minute or two on a CPU, through the same train
code path as the driving tasks (``hanoiworld train --task hanoiworld/delayed``): observations
are ``Box(0, 255, (64, 64, 3), uint8)`` frames of big solid colour blocks (so a tiny CNN or a
tiny random encoder sees them), actions are ``Discrete(n)``, episodes are a few steps long, and
the optimal and the uniform-random policies' expected returns are class attributes.

======================  ==============================================  =====================
gymnasium id            what pays                                       returns (defaults)
======================  ==============================================  =====================
``hanoiworld/bandit``   the frames show a context colour; the action    optimal 4, uniform
                        of that colour's index pays 1 every step (one   4/3 (4 steps, 3
                        context per episode; ``resample=True``: a new   actions)
                        one every step)
``hanoiworld/delayed``  the first step shows a cue; the action taken    optimal 1, uniform 0
                        there decides whether, ``delay`` steps later,   (2 actions)
                        the episode ends with +1 or with a crash (-1)
======================  ==============================================  =====================

Both are reproducible: ``reset(seed=s)`` draws the episode's contexts (or cue) from gymnasium's
``np_random`` seeded with ``s``, so the same seed and the same actions give the same frames and
rewards. Both pass ``gymnasium.utils.env_checker.check_env``.

Frame layout (64 x 64, rows from the top): rows 0-7 a *feedback strip* (black at reset; then
what the last step did: green when it paid, red when it did not or crashed, grey when it
carried no reward), rows 8-55 the task's picture, rows 56-63 a *progress bar* (white, width
proportional to the step in the episode), so that every frame of an episode differs and the
end of an episode is visible (a world model needs both to predict rewards and continuation).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium
import numpy as np

FRAME_SHAPE = (64, 64, 3)
"""Observation shape (H, W, C), uint8, as the driving tasks."""

PALETTE = np.array(
    [
        (230, 40, 40),  # red
        (40, 200, 60),  # green
        (50, 90, 240),  # blue
        (240, 220, 40),  # yellow
        (200, 60, 220),  # magenta
        (40, 220, 220),  # cyan
    ],
    dtype=np.uint8,
)
"""Context colours of the bandit (index = the action that pays); at most 6 actions."""

_PAID, _UNPAID, _NEUTRAL = (40, 220, 60), (230, 30, 30), (110, 110, 110)
_BACKGROUND = (20, 20, 20)
_STRIP, _BAR = slice(0, 8), slice(56, 64)
_PICTURE = slice(8, 56)


def _blank() -> np.ndarray:
    frame = np.empty(FRAME_SHAPE, np.uint8)
    frame[:] = _BACKGROUND
    return frame


def _progress(frame: np.ndarray, step: int, steps: int) -> None:
    """Draws the progress bar: ``step / steps`` of the width, white."""
    width = int(round(64 * step / steps))
    frame[_BAR, :width] = 255


class _ToyEnv(gymnasium.Env, gymnasium.utils.RecordConstructorArgs):
    """What both toy tasks share: the frame, ``render``, reset bookkeeping."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, render_mode: str | None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: None, 'rgb_array'")
        self.render_mode = render_mode
        self.observation_space = gymnasium.spaces.Box(0, 255, FRAME_SHAPE, dtype=np.uint8)
        self._frame = _blank()
        self._started = False

    def render(self) -> np.ndarray | None:
        """The current frame ``uint8 [64, 64, 3]`` with ``render_mode="rgb_array"``, else None."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode returns None")
            return None
        return self._frame.copy()

    def _check_step(self, action: Any) -> int:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        return int(action)


class ContextualBandit(_ToyEnv):
    """Each frame shows one of ``n_actions`` colours; the action of that index pays 1.

    An episode is ``steps`` steps. The reset draws a context uniformly, and the picture (rows
    8-55) is filled with its colour (:data:`PALETTE`); it stays for the episode (with
    ``resample=True`` every step draws a fresh one: the same returns, but a world model must then
    predict a random next frame). The reward of a step is 1 when the action equals the context
    shown before it, else 0. The feedback strip of the next frame shows whether it paid; the
    frame after the last step shows no context (grey). Never crashes (``info`` has no
    ``crashed``: evaluation reports no collision rate).

    ``info``: ``context`` (of the frame returned; -1 on the last), ``correct`` (step only).

    Args:
        n_actions: number of contexts and actions, 2..6.
        steps: steps per episode.
        resample: draw a new context every step (False: one per episode).
        render_mode: None or "rgb_array".
    """

    def __init__(
        self,
        n_actions: int = 3,
        steps: int = 4,
        resample: bool = False,
        render_mode: str | None = None,
    ) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(
            self, n_actions=n_actions, steps=steps, resample=resample, render_mode=render_mode
        )
        if not 2 <= n_actions <= len(PALETTE):
            raise ValueError(f"n_actions must be in 2..{len(PALETTE)}, got {n_actions}")
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        super().__init__(render_mode)
        self.n_actions, self.steps, self.resample = n_actions, steps, resample
        self.action_space = gymnasium.spaces.Discrete(n_actions)
        self._t = 0
        self._context = -1
        self._episode_context = -1

    @property
    def optimal_return(self) -> float:
        """Expected return of the best policy: every step pays."""
        return float(self.steps)

    @property
    def uniform_return(self) -> float:
        """Expected return of the uniformly random policy: ``steps / n_actions``."""
        return self.steps / self.n_actions

    def _draw(self, feedback: tuple[int, int, int] | None) -> np.ndarray:
        frame = _blank()
        if feedback is not None:
            frame[_STRIP] = feedback
        frame[_PICTURE] = PALETTE[self._context] if self._context >= 0 else _NEUTRAL
        _progress(frame, self._t, self.steps)
        self._frame = frame
        return frame.copy()

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._started = True
        self._t = 0
        self._context = self._episode_context = int(self.np_random.integers(self.n_actions))
        return self._draw(None), {"context": self._context}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = self._check_step(action)
        correct = action == self._context
        self._t += 1
        terminated = self._t >= self.steps
        if terminated:
            self._context = -1
        elif self.resample:
            self._context = int(self.np_random.integers(self.n_actions))
        else:
            self._context = self._episode_context
        frame = self._draw(_PAID if correct else _UNPAID)
        if terminated:
            self._started = False
        info = {"context": self._context, "correct": bool(correct)}
        return frame, float(correct), terminated, False, info


class DelayedConsequence(_ToyEnv):
    """The first action decides whether a reward or a crash comes ``delay`` steps later.

    At reset a cue is drawn uniformly from ``n_actions`` lanes and shown as a yellow block in
    the top half of the picture, in the cue's column (the picture is split into ``n_actions``
    columns); it stays visible all episode. The first action picks a lane, shown from then on as
    a block in that column of the bottom half: green on the cue's lane, red on another (the
    consequence is visible at once, like a car that has committed to a lane; only its reward is
    delayed). The next ``delay - 1`` steps pay 0 whatever the action (grey feedback); the step
    after them ends the episode (terminated): +1 if the chosen lane was the cue's (green frame),
    -1 and ``info["crashed"] = True`` otherwise (red frame). An episode is ``delay + 1`` steps;
    only the first action matters, and its reward comes ``delay`` steps after it, so it is
    learned only by carrying credit back over the zero-reward steps (an imagined rollout of at
    least ``delay + 1`` steps, or a critic that bootstraps over them).

    ``info`` on every step: ``crashed`` (True only on a crash step), ``cue``, ``choice`` (-1
    before the first action), ``success`` (True on the last step of an episode without a crash).

    Args:
        n_actions: lanes and actions, 2..4.
        delay: steps between the choice and its outcome, >= 1.
        render_mode: None or "rgb_array".
    """

    def __init__(self, n_actions: int = 2, delay: int = 4, render_mode: str | None = None) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(
            self, n_actions=n_actions, delay=delay, render_mode=render_mode
        )
        if not 2 <= n_actions <= 4:
            raise ValueError(f"n_actions must be in 2..4, got {n_actions}")
        if delay < 1:
            raise ValueError(f"delay must be >= 1, got {delay}")
        super().__init__(render_mode)
        self.n_actions, self.delay = n_actions, delay
        self.action_space = gymnasium.spaces.Discrete(n_actions)
        self._t = 0
        self._cue = 0
        self._choice = -1

    @property
    def optimal_return(self) -> float:
        """Expected return of the best policy: the cue's lane, +1."""
        return 1.0

    @property
    def uniform_return(self) -> float:
        """Expected return of the uniformly random policy: ``(1 - (n - 1)) / n``, 0 for n = 2."""
        return (1.0 - (self.n_actions - 1)) / self.n_actions

    @property
    def steps(self) -> int:
        """Steps per episode: the choice, then ``delay``."""
        return self.delay + 1

    def _column(self, lane: int) -> slice:
        width = 64 // self.n_actions
        return slice(lane * width + 2, (lane + 1) * width - 2)

    def _draw(self, feedback: tuple[int, int, int] | None, outcome: bool | None) -> np.ndarray:
        frame = _blank()
        if feedback is not None:
            frame[_STRIP] = feedback
        if outcome is not None:  # the end: the whole picture says how it went
            frame[_PICTURE] = _PAID if outcome else _UNPAID
        frame[10:30, self._column(self._cue)] = (240, 220, 40)
        if self._choice >= 0:
            # The lane's colour says where it leads, so that after the choice every prediction
            # (frames, reward, value) reads one visible feature; only the choice itself must
            # relate the cue to the action.
            safe = self._choice == self._cue
            frame[34:54, self._column(self._choice)] = (120, 255, 140) if safe else (255, 120, 60)
        _progress(frame, self._t, self.steps)
        self._frame = frame
        return frame.copy()

    def _info(self, crashed: bool, success: bool) -> dict[str, Any]:
        return {"crashed": crashed, "success": success, "cue": self._cue, "choice": self._choice}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._started = True
        self._t = 0
        self._cue = int(self.np_random.integers(self.n_actions))
        self._choice = -1
        return self._draw(None, None), self._info(False, False)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = self._check_step(action)
        if self._t == 0:
            self._choice = action
        self._t += 1
        if self._t < self.steps:
            return self._draw(_NEUTRAL, None), 0.0, False, False, self._info(False, False)
        self._started = False
        safe = self._choice == self._cue
        frame = self._draw(_PAID if safe else _UNPAID, safe)
        return frame, 1.0 if safe else -1.0, True, False, self._info(not safe, safe)


TOY_TASKS: dict[str, type[_ToyEnv]] = {
    "hanoiworld/bandit": ContextualBandit,
    "hanoiworld/delayed": DelayedConsequence,
}
"""gymnasium id -> env class of the toy tasks (registered by :func:`register_toy_envs`)."""


def register_toy_envs() -> None:
    """Registers the ids of :data:`TOY_TASKS` with gymnasium (idempotent).

    Runs when :mod:`hanoiworld_jax.envs` is imported; the ids' kwargs are the classes'
    constructor arguments, e.g. ``gymnasium.make("hanoiworld/delayed", delay=6)``. No step limit:
    the episodes end themselves.
    """
    registry = gymnasium.envs.registration.registry
    for env_id, cls in TOY_TASKS.items():
        entry_point = f"{__name__}:{cls.__name__}"
        if env_id in registry and registry[env_id].entry_point == entry_point:
            continue
        gymnasium.register(id=env_id, entry_point=entry_point)
