"""Any gymnasium task as a ``--task``: the resolver of task names (host code).

``hanoiworld train --task`` and ``hanoiworld evaluate --task`` take

- a driving task, a key of :data:`~hanoiworld_jax.envs.TASKS` (``highway-fast``), or its
  gymnasium id (``hanoiworld/highway-fast``, the same task);
- a registered gymnasium id, e.g. the toy tasks ``hanoiworld/bandit`` and
  ``hanoiworld/delayed`` (:mod:`hanoiworld_jax.envs.toy`), or ``module:Env-v0`` (gymnasium
  imports ``module`` first, which registers the id);
- ``package.module:callable``: a callable taking no arguments and returning a
  ``gymnasium.Env``.

:func:`resolve_task` checks it once and returns a :class:`TaskRef`. The agents read 64x64 RGB
frames and act with ``Discrete(n)`` indices or 1-D boxes in [-1, 1], so a task's observation
space must be ``Box(0, 255, (64, 64, 3), uint8)`` and its action space ``Discrete(n)`` (start 0)
or ``Box(-1, 1, (d,))``; anything else is a ``ValueError`` naming the space and the wrapper that
fixes it. Checking builds the env once (and closes it); the result is cached per name.

What differs for a task that is not a driving task ("external"):

- its reward is the one its env returns: ``reward`` must stay at its default (``"paper"``;
  ``"env"`` chooses highway-env's own reward, which only the driving tasks have);
- ``action`` must name its action space: ``"discrete"`` for ``Discrete(n)``, ``"continuous"``
  for a box (a mismatch is refused, not silently replaced);
- ``render`` is ignored (only the driving tasks can skip drawing frames);
- it has no scripted policies: evaluation takes ``random`` (uniform over its action space,
  :class:`SpaceRandomPolicy`), the encoder stage collects frames with it;
- its ``info`` may lack the driving fields (``crashed``, ``speed``, ...): evaluation reports
  what is there (a collision rate only when ``info`` has ``crashed``).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib
import re
from typing import Any, Literal

import gymnasium
import numpy as np

from hanoiworld_jax.envs.tasks import GYMNASIUM_NAMESPACE, TASKS, make_env

FRAME_SHAPE = (64, 64, 3)
"""The observation every agent reads: uint8 (H, W, C)."""

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")

_OBS_FIX = (
    "the agents read 64x64 RGB frames: give the env a Box(0, 255, (64, 64, 3), uint8) "
    "observation, e.g. gymnasium.wrappers.ResizeObservation(gymnasium.wrappers."
    "AddRenderObservation(env, render_only=True), (64, 64)) on an env made with "
    "render_mode='rgb_array', behind a package.module:callable --task"
)


@dataclasses.dataclass(frozen=True)
class TaskRef:
    """A checked ``--task``: what kind it is, its action space and how to build it.

    Only strings and numbers: picklable, so that ``functools.partial(make_task_env, name)``
    can build the env in a collector's worker process.
    """

    name: str
    """The name as given (``highway-fast``, ``hanoiworld/bandit``, ``pkg.mod:make``); a driving
    task's gymnasium id is replaced by the task's name."""
    kind: Literal["driving", "gymnasium", "callable"]
    """A driving task of :data:`TASKS`, a registered gymnasium id, or ``module:callable``."""
    discrete: bool
    """External tasks: ``Discrete(n)`` (True) or a box (False). Driving tasks: True (their
    default; ``action="continuous"`` gives a 2-D box on the highway tasks)."""
    action_size: int
    """n actions (discrete) or the box's dimension."""

    @property
    def driving(self) -> bool:
        """One of the paper's driving tasks (paper reward, scripted policies, rich info)."""
        return self.kind == "driving"

    @property
    def scripted(self) -> bool:
        """Whether the scripted policies (idle, slower, safe, ...) exist: driving tasks only."""
        return self.driving

    @property
    def safe_name(self) -> str:
        """A filesystem-safe name for run directories and encoder caches: the driving tasks'
        own names, otherwise every run of characters outside ``[A-Za-z0-9._-]`` (``/``, ``:``)
        replaced by ``-`` (``hanoiworld/bandit`` -> ``hanoiworld-bandit``)."""
        return _UNSAFE.sub("-", self.name).strip("-") or "task"

    def action_space(self, action: str = "discrete") -> tuple[bool, int]:
        """``(discrete, size)`` of the agent's actions under the ``action`` option.

        Raises:
            ValueError: an external task whose action space ``action`` does not name.
        """
        if self.driving:
            return (True, 5) if action == "discrete" else (False, 2)
        self.check_options(action=action)
        return self.discrete, self.action_size

    def check_options(self, *, reward: str = "paper", action: str = "discrete") -> None:
        """Refuses ``reward``/``action`` options an external task cannot honour (module
        docstring); a no-op for driving tasks (``make_env`` checks those).

        Raises:
            ValueError: naming the option and the fix.
        """
        if self.driving:
            return
        if reward != "paper":
            raise ValueError(
                f"reward={reward!r} chooses highway-env's own reward on the driving tasks; "
                f"task {self.name!r} trains on the reward its env returns: leave reward "
                "(--reward) at its default 'paper'"
            )
        want = "discrete" if self.discrete else "continuous"
        if action != want:
            space = f"Discrete({self.action_size})" if self.discrete else f"Box({self.action_size})"
            raise ValueError(
                f"task {self.name!r} has a {space} action space: use action={want!r} "
                f"(--action {want}), not {action!r}"
            )

    def make(
        self, *, reward: str = "paper", action: str = "discrete", render: bool = True
    ) -> gymnasium.Env:
        """Builds the env. Driving tasks: :func:`~hanoiworld_jax.envs.make_env`; external ones:
        ``gymnasium.make(id)`` or ``callable()`` (``render`` ignored; ``reward`` and ``action``
        checked by :meth:`check_options`)."""
        if self.driving:
            return make_env(self.name, reward=reward, action=action, render=render)
        self.check_options(reward=reward, action=action)
        return _build_external(self.name, self.kind)


def _build_external(name: str, kind: str) -> gymnasium.Env:
    if kind == "gymnasium":
        # Our checks replace gymnasium's env checker (which warns on every make).
        return gymnasium.make(name, disable_env_checker=True)
    module_name, attr = name.split(":", 1)
    env = getattr(importlib.import_module(module_name), attr)()
    if not isinstance(env, gymnasium.Env):
        raise ValueError(
            f"task {name!r}: {attr}() returned {type(env).__name__}, not a gymnasium.Env; "
            "the callable must take no arguments and return a gymnasium environment"
        )
    return env


def _driving_name(name: str) -> str | None:
    """The driving task named by ``name`` or by its gymnasium id, else None."""
    if name in TASKS:
        return name
    prefix = f"{GYMNASIUM_NAMESPACE}/"
    for candidate in (name, name.split(":", 1)[-1]):
        if candidate.startswith(prefix) and candidate[len(prefix) :] in TASKS:
            return candidate[len(prefix) :]
    return None


def _kind(name: str) -> Literal["gymnasium", "callable"]:
    """Whether ``name`` is a gymnasium id or ``module:callable``.

    Raises:
        ValueError: neither (the message says what was tried and how to spell each).
    """
    valid = (
        f"a --task is a driving task ({', '.join(TASKS)}), a registered gymnasium id (e.g. "
        "hanoiworld/bandit), or package.module:callable returning a gymnasium.Env"
    )
    if ":" in name:
        module_name, attr = name.split(":", 1)
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:
            raise ValueError(
                f"task {name!r}: cannot import module {module_name!r} ({err}); {valid}"
            ) from None
        if callable(getattr(module, attr, None)):
            return "callable"
        if attr in gymnasium.envs.registration.registry:
            return "gymnasium"  # module:Env-v0, importing the module registered the id
        raise ValueError(
            f"task {name!r}: module {module_name!r} has no callable {attr!r} and registers no "
            f"gymnasium id {attr!r}; {valid}"
        )
    try:
        gymnasium.spec(name)
    except gymnasium.error.Error as err:
        raise ValueError(f"unknown task {name!r} ({err}); {valid}") from None
    return "gymnasium"


def _describe(space: Any) -> str:
    """A space in one short line (a Box's repr lists every bound)."""
    if isinstance(space, gymnasium.spaces.Box):
        return f"Box(shape={space.shape}, dtype={space.dtype})"
    return str(space)


def check_spaces(name: str, observation_space: Any, action_space: Any) -> tuple[bool, int]:
    """``(discrete, size)`` of a task's action space, after checking both spaces.

    Raises:
        ValueError: an observation space other than ``Box(0, 255, (64, 64, 3), uint8)``, or an
            action space other than ``Discrete(n)`` (start 0) or ``Box(-1, 1, (d,))``.
    """
    obs = observation_space
    if not (
        isinstance(obs, gymnasium.spaces.Box) and obs.shape == FRAME_SHAPE and obs.dtype == np.uint8
    ):
        raise ValueError(
            f"task {name!r}: observation space {_describe(obs)} is not 64x64x3 uint8; {_OBS_FIX}"
        )
    act = action_space
    if isinstance(act, gymnasium.spaces.Discrete):
        if int(act.start) != 0:
            raise ValueError(
                f"task {name!r}: action space {act} starts at {act.start}; the agents act with "
                "indices 0..n-1: shift it (a gymnasium.ActionWrapper adding the start)"
            )
        return True, int(act.n)
    if isinstance(act, gymnasium.spaces.Box):
        if len(act.shape) != 1:
            raise ValueError(
                f"task {name!r}: action space {act} is not 1-D; the agents act with a vector in "
                "[-1, 1]^d: flatten it (gymnasium.wrappers.FlattenObservation's action "
                "counterpart, a gymnasium.ActionWrapper)"
            )
        if not (np.all(act.low == -1.0) and np.all(act.high == 1.0)):
            raise ValueError(
                f"task {name!r}: action space {act} is not [-1, 1]^{act.shape[0]}; the agents "
                "act in [-1, 1]: wrap the env in gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)"
            )
        return False, int(act.shape[0])
    raise ValueError(
        f"task {name!r}: action space {act} is neither Discrete(n) nor a 1-D Box in [-1, 1]; "
        "the agents act with one of those: wrap the env (a gymnasium.ActionWrapper) to map one "
        "onto it"
    )


@functools.lru_cache(maxsize=64)
def resolve_task(name: str) -> TaskRef:
    """The :class:`TaskRef` of a ``--task`` (module docstring), checked.

    Driving tasks are known without building an env; an external task is built once, its
    spaces are checked (:func:`check_spaces`) and it is closed. Cached per name.

    Raises:
        ValueError: an unknown id, a ``module:callable`` that does not import, is not callable
            or does not return a ``gymnasium.Env``, or spaces the agents cannot use; the message
            names the problem and the fix.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"task must be a non-empty string, got {name!r}")
    driving = _driving_name(name)
    if driving is not None:
        return TaskRef(driving, "driving", True, 5)
    kind = _kind(name)
    try:
        env = _build_external(name, kind)
    except Exception as err:  # whatever the env's constructor raises
        if isinstance(err, ValueError):
            raise
        raise ValueError(f"task {name!r}: building the env failed: {err!r}") from err
    try:
        discrete, size = check_spaces(name, env.observation_space, env.action_space)
    finally:
        env.close()
    return TaskRef(name, kind, discrete, size)


def make_task_env(
    task: str, *, reward: str = "paper", action: str = "discrete", render: bool = True
) -> gymnasium.Env:
    """Builds any ``--task`` (:meth:`TaskRef.make`); picklable with ``functools.partial``.

    Raises:
        ValueError: as :func:`resolve_task` and :meth:`TaskRef.check_options`.
    """
    return resolve_task(task).make(reward=reward, action=action, render=render)


class SpaceRandomPolicy:
    """Uniformly random actions from the env's own action space, re-seeded by ``reset``: the
    ``random`` policy of a task without scripted policies (the evaluation protocol's
    ``reset(seed)``, ``act(obs, env)``)."""

    name = "random"

    def __init__(self, seed: int = 0) -> None:
        self._seed = seed
        self._space: Any = None

    def reset(self, seed: int) -> None:
        self._seed = seed
        self._space = None  # seeded on the first act, from the env it is given

    def act(self, obs: np.ndarray, env: gymnasium.Env) -> Any:
        del obs
        if self._space is None:
            # A copy, so that seeding it leaves the env's own action_space RNG alone.
            self._space = copy.deepcopy(env.action_space)
            # Not the episode seed itself: an env that draws its scenario from the same seed
            # with the same generator would see the policy's draws repeat its own.
            seed = np.random.SeedSequence([self._seed, 0x5EED]).generate_state(1)[0]
            self._space.seed(int(seed))
        action = self._space.sample()
        return int(action) if np.ndim(action) == 0 else np.asarray(action, np.float32)
