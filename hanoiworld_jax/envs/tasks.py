"""The paper's driving tasks as gymnasium environments with 64x64 RGB frames. Host code.

Seven tasks, all on highway-env 1.12.1's ``-v0`` ids (the paper predates the ``-v1`` ids, whose NPCs
behave differently), all with a 5 Hz policy (one action per 0.2 s):

========================  ==================  ====================================  ===========
task                      highway-env id      changes to the id's defaults          step limit
========================  ==================  ====================================  ===========
``highway``               highway-v0          50 vehicles, density 1.5              200
``merge``                 merge-v0            --                                    800
``roundabout``            roundabout-v0       --                                    800
``highway-fast``          highway-fast-v0     (its own 20 vehicles, 3 lanes, 5 Hz   200
                                              simulation, no NPC-NPC collisions)
``merge-fast``            merge-v0            simulation_frequency 5                800
``roundabout-fast``       roundabout-v0       simulation_frequency 5                800
``roundabout-fast-zoom``  roundabout-v0       roundabout-fast, drawn at 1.5 px/m    800
========================  ==================  ====================================  ===========

``roundabout-fast-zoom`` is ``roundabout-fast``'s simulation (the same episodes seed for seed,
so the same scripted floors) seen closer: 1.5 px/m instead of 1.0, a 43 m square instead of
64 m, cars 7.5 x 3 px instead of 5 x 2. It tests whether the frame agents' roundabout crashes
come from what a 64 x 64 frame resolves (the README's "finer view of the ring").

Each env keeps its own end (highway: ``duration`` 40 s = 200 steps, highway-fast 30 s = 151
steps (highway-env's time accumulates 0.2 s in floating point and stops at time >= 30); merge:
ego past x = 370 m, crash; roundabout: 11 s = 56 steps, crash) and gets a gymnasium ``TimeLimit``
at the table's step limit on top (a truncation, not a termination). With 5 Hz the highway limit
coincides with highway-v0's 40 s; on merge and roundabout the env's own end comes first.

Measured episode lengths (policy steps, render=False, seeds 0-4; highway seeds 0-1):
always-SLOWER: highway 200, highway-fast 151, merge / merge-fast 79-84 (ego past x = 370 m at
20 m/s), roundabout / roundabout-fast 56 (it stops before the ring). Random: highway 10-29,
highway-fast 9-89, merge 20-70, roundabout 8 or 56 (crash or time-out).

Observation: ``uint8 [64, 64, 3]`` (H, W, C), drawn once per policy step by highway-env's
renderer (see :mod:`hanoiworld_jax.envs.render` for the scale); or, with ``obs="kinematics"``
(the state-observation control), highway-env's Kinematics observation flattened to ``float32
[42]`` in [-1, 1] (:data:`KINEMATICS_FEATURES` of the ego and its 5 nearest vehicles, see
:func:`kinematics_observation_config`), with the frame, when ``render=True``, in
``info["frame"]`` for videos. Actions: ``Discrete(5)`` meta-actions (0 LANE_LEFT, 1 IDLE,
2 LANE_RIGHT, 3 FASTER, 4 SLOWER), or on the highway tasks ``Box(-1, 1, (2,))``
[acceleration, steering] mapped to +-5 m/s^2 and +-pi/4 rad. merge-v0 and roundabout-v0 crash
on 2-D continuous actions in highway-env 1.12.1 and are refused.

Rewards: ``reward="paper"`` (default; :mod:`hanoiworld_jax.envs.reward`) or ``reward="env"``
(highway-env's own). Both are in ``info`` on every step, with the shaped terms, so one run
gives both returns.

gymnasium ids. Importing :mod:`hanoiworld_jax.envs` registers ``hanoiworld/<task>`` for every
task (:func:`register_envs`), with the table's step limit as ``max_episode_steps``;
``make_env(task, **kw)`` is ``gymnasium.make("hanoiworld/<task>", disable_env_checker=True,
**kw)``. Both build the same stack, the one gymnasium's own ``make`` builds::

    EpisodeEnd(TimeLimit(OrderEnforcing(DrivingEnv(highway-env))))

The entry point (:func:`create_driving_env`) builds ``DrivingEnv(highway-env)``; gymnasium adds
``OrderEnforcing`` and the one ``TimeLimit``, then the registered additional wrapper
:class:`EpisodeEnd`. The paper reward pays its success bonus on the last step of an episode, and
a ``TimeLimit`` outside ``DrivingEnv`` ends episodes that ``DrivingEnv`` cannot see end, so
:class:`EpisodeEnd`, outside the ``TimeLimit``, asks ``DrivingEnv`` to finish such an episode
(:meth:`DrivingEnv.finish_episode`): the rewards and infos are those of ``DrivingEnv`` with the
limit inside. Every wrapper records its constructor arguments, so ``gymnasium.make(env.spec)``
re-creates an env.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping
from typing import Any

import gymnasium
import numpy as np

from hanoiworld_jax.envs import reward as reward_lib
from hanoiworld_jax.envs.render import FrameRenderer, RenderSpec, ensure_offscreen_video

ACTION_NAMES: tuple[str, ...] = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
"""highway-env's DiscreteMetaAction order."""
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)


def action_names(num_actions: int, task: str) -> list[str]:
    """highway-env's meta-action names on the driving tasks (5 actions), else ``a0..``."""
    if num_actions == len(ACTION_NAMES) and not ("/" in task or ":" in task):
        return list(ACTION_NAMES)
    return [f"a{i}" for i in range(num_actions)]


REWARD_MODES: tuple[str, ...] = ("paper", "env")
ACTION_MODES: tuple[str, ...] = ("discrete", "continuous")
OBS_MODES: tuple[str, ...] = ("frames", "kinematics")
"""``obs`` values: rendered 64x64 RGB frames, or highway-env's Kinematics state vector."""

# Keys of the highway-env config that make_env owns: the observation is replaced by our frames
# (or set to Kinematics with ``obs="kinematics"``) and the action type is chosen with
# make_env's ``action`` argument.
_RESERVED_KEYS = ("observation", "action")
# highway-env computes this observation on every step; an empty attribute list makes it free
# (the default Kinematics observation builds a pandas table each step). Dynamics do not depend
# on the observation type.
_CHEAP_OBSERVATION = {"type": "AttributesObservation", "attributes": []}

KINEMATICS_FEATURES: tuple[str, ...] = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
"""Per-vehicle features of the kinematics observation: highway-env's defaults (presence, x,
y, vx, vy) plus the heading as (cos, sin), which the roundabout needs (a bounded encoding)."""
KINEMATICS_VEHICLES = 6
"""Rows of the kinematics observation: the ego, then its 5 nearest vehicles (zero rows when
fewer are within highway-env's perception distance, 200 m)."""
KINEMATICS_DIM = KINEMATICS_VEHICLES * len(KINEMATICS_FEATURES)
"""Width of the flattened kinematics observation (42)."""
# Normalisation ranges ([min, max] -> [-1, 1], then clipped), fixed per road so that every
# episode is scaled alike (highway-env's default derives them from the ego's lane count at
# each reset). Straight roads: x covers the perception range that matters (+-100 m), y the
# widest road and the merge ramp (+-16 m = 4 lanes), speeds Vehicle.MAX_SPEED (+-40 m/s).
# The roundabout: roundabout-v0's own +-100 m (the ring and its access roads) and speeds
# +-20 m/s (the ego's target speeds are 0, 8, 16 m/s; relative speeds reach 2x that only
# head-on, where the clip costs little).
_KINEMATICS_RANGES: dict[str, dict[str, list[float]]] = {
    "straight": {
        "x": [-100.0, 100.0],
        "y": [-16.0, 16.0],
        "vx": [-40.0, 40.0],
        "vy": [-40.0, 40.0],
    },
    "roundabout-v0": {
        "x": [-100.0, 100.0],
        "y": [-100.0, 100.0],
        "vx": [-20.0, 20.0],
        "vy": [-20.0, 20.0],
    },
}

HIGHWAY_RENDER = RenderSpec(scaling=1.25, centering=(0.25, 0.5))
ROUNDABOUT_RENDER = RenderSpec(scaling=1.0, centering=(0.5, 0.6))
ROUNDABOUT_ZOOM_RENDER = RenderSpec(scaling=1.5, centering=(0.5, 0.6))
"""The zoomed roundabout view: at 1.5 px/m the ring's near half and the entry stay in view
(2.0 px/m loses the ring traffic that is about to reach the entry), and a car covers 2.25x
the pixels it does at 1.0."""


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One driving task."""

    name: str
    """Task name (a key of :data:`TASKS`)."""
    env_id: str
    """highway-env gymnasium id (-v0)."""
    env_config: Mapping[str, Any]
    """highway-env config overrides applied on top of the id's defaults."""
    max_episode_steps: int
    """TimeLimit in policy steps (truncation), on top of the env's own end."""
    policy_frequency: int
    """Actions per simulated second (Hz)."""
    continuous_ok: bool
    """Whether ``action="continuous"`` is supported."""
    reward_params: reward_lib.RewardParams
    """The paper's Table 1 column for this task."""
    render: RenderSpec = HIGHWAY_RENDER
    """Frame size and scale."""

    def __post_init__(self) -> None:
        if not self.env_id.endswith("-v0"):
            raise ValueError(f"env_id must be a -v0 id (the paper's), got {self.env_id!r}")
        if self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        if self.policy_frequency < 1:
            raise ValueError(f"policy_frequency must be >= 1 Hz, got {self.policy_frequency}")
        bad = [k for k in _RESERVED_KEYS if k in self.env_config]
        if bad:
            raise ValueError(f"env_config must not set {bad}: make_env owns them")
        # A read-only copy, so that a TaskSpec cannot be changed through its dict.
        object.__setattr__(self, "env_config", types.MappingProxyType(dict(self.env_config)))

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        # A mappingproxy cannot be pickled or deep-copied; rebuild from a plain dict instead
        # (gymnasium deep-copies wrapper constructor arguments, a TaskSpec among them).
        values = [getattr(self, f.name) for f in dataclasses.fields(self)]
        return (type(self), tuple(dict(v) if isinstance(v, Mapping) else v for v in values))


TASKS: dict[str, TaskSpec] = {
    "highway": TaskSpec(
        name="highway",
        env_id="highway-v0",
        env_config={"vehicles_count": 50, "vehicles_density": 1.5},
        max_episode_steps=200,
        policy_frequency=5,
        continuous_ok=True,
        reward_params=reward_lib.HIGHWAY_REWARD,
    ),
    "merge": TaskSpec(
        name="merge",
        env_id="merge-v0",
        env_config={},
        max_episode_steps=800,
        policy_frequency=5,
        continuous_ok=False,
        reward_params=reward_lib.MERGE_REWARD,
    ),
    "roundabout": TaskSpec(
        name="roundabout",
        env_id="roundabout-v0",
        env_config={},
        max_episode_steps=800,
        policy_frequency=5,
        continuous_ok=False,
        reward_params=reward_lib.ROUNDABOUT_REWARD,
        render=ROUNDABOUT_RENDER,
    ),
    "highway-fast": TaskSpec(
        name="highway-fast",
        env_id="highway-fast-v0",
        env_config={},
        max_episode_steps=200,
        policy_frequency=5,
        continuous_ok=True,
        reward_params=reward_lib.HIGHWAY_REWARD,
    ),
    "merge-fast": TaskSpec(
        name="merge-fast",
        env_id="merge-v0",
        env_config={"simulation_frequency": 5},
        max_episode_steps=800,
        policy_frequency=5,
        continuous_ok=False,
        reward_params=reward_lib.MERGE_REWARD,
    ),
    "roundabout-fast": TaskSpec(
        name="roundabout-fast",
        env_id="roundabout-v0",
        env_config={"simulation_frequency": 5},
        max_episode_steps=800,
        policy_frequency=5,
        continuous_ok=False,
        reward_params=reward_lib.ROUNDABOUT_REWARD,
        render=ROUNDABOUT_RENDER,
    ),
}
"""The paper's tasks, their CPU-friendly variants and a closer view of one, by name."""

# The closer view of the ring: roundabout-fast's simulation in every field but the drawing.
TASKS["roundabout-fast-zoom"] = dataclasses.replace(
    TASKS["roundabout-fast"], name="roundabout-fast-zoom", render=ROUNDABOUT_ZOOM_RENDER
)


def _valid(values: Any) -> str:
    return ", ".join(repr(v) for v in values)


def get_task(task: str) -> TaskSpec:
    """The :class:`TaskSpec` named ``task``; ValueError listing the valid names otherwise."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {_valid(TASKS)}")
    return TASKS[task]


def kinematics_observation_config(task: TaskSpec | str) -> dict[str, Any]:
    """highway-env's ``observation`` config of the kinematics mode for ``task``.

    A ``Kinematics`` observation of :data:`KINEMATICS_VEHICLES` rows (the ego first, then the
    nearest vehicles sorted by distance, ahead and behind: the frames show 13 m behind the ego
    too, and rear-end hits count as crashes) of :data:`KINEMATICS_FEATURES`; the other
    vehicles relative to the ego (``absolute=False``), the ego's own row absolute (highway-env's
    convention: its y is its lane, its x saturates); normalised to [-1, 1] and clipped with
    fixed per-road ranges (module comment at ``_KINEMATICS_RANGES``).
    """
    task_spec = get_task(task) if isinstance(task, str) else task
    ranges = _KINEMATICS_RANGES.get(task_spec.env_id, _KINEMATICS_RANGES["straight"])
    return {
        "type": "Kinematics",
        "vehicles_count": KINEMATICS_VEHICLES,
        "features": list(KINEMATICS_FEATURES),
        "features_range": {k: list(v) for k, v in ranges.items()},
        "absolute": False,
        "order": "sorted",
        "normalize": True,
        "clip": True,
        "see_behind": True,
    }


GYMNASIUM_NAMESPACE = "hanoiworld"
"""Namespace of the registered gymnasium ids: ``hanoiworld/<task>``."""

RENDER_MODES: tuple[str, ...] = ("rgb_array",)
"""``render_mode`` values: ``render()`` returns the current frame, drawn like an observation."""


def gymnasium_id(task: str) -> str:
    """The gymnasium id of ``task``: ``"hanoiworld/<task>"``."""
    return f"{GYMNASIUM_NAMESPACE}/{task}"


def _register_highway_env() -> None:
    ensure_offscreen_video()
    import highway_env  # noqa: F401  (importing it registers the ids)


def _highway_env_creator(env_id: str) -> Any:
    _register_highway_env()
    return gymnasium.envs.registration.load_env_creator(gymnasium.spec(env_id).entry_point)


def _default_env_config(env_id: str) -> dict[str, Any]:
    return _highway_env_creator(env_id).default_config()


def _npc_crashed(base: Any) -> int:
    """How many vehicles other than the ego have crashed (``vehicle.crashed``)."""
    ego = base.vehicle
    return sum(bool(getattr(v, "crashed", False)) for v in base.road.vehicles if v is not ego)


class DrivingEnv(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """A highway-env task with RGB frames, the paper's reward and rich ``info``.

    Wraps a highway-env environment configured for the task; :func:`make_env` and
    ``gymnasium.make("hanoiworld/<task>")`` build it with a ``TimeLimit`` and :class:`EpisodeEnd`
    on top (module docstring). ``info`` on reset and on every step holds: ``crashed``,
    ``offroad``, ``npc_crashed`` (how many other vehicles have crashed, into each other or into
    the ego: highway-env's NPCs collide among themselves and their wrecks stay on the road),
    ``npc_crashed_before`` (that count when the step began: a wreck already there when the ego
    crashed), ``speed`` (m/s), ``forward_speed`` (m/s along the lane), ``progress`` (m along
    the route this step), ``lane_change``, ``reward_env``, ``reward_paper``, ``reward_terms``
    (dict keyed by ``reward.TERM_NAMES``), ``success`` (True on the last step of an episode that
    ends without a crash), ``position`` (world x, y in m), ``task``. On reset the per-step
    quantities are 0 / False.

    The last step of an episode is one where the wrapped env terminates or truncates, or one
    that a wrapper outside ends (a ``TimeLimit``) and reports through :meth:`finish_episode`.

    Args:
        env: a highway-env environment configured for the task (possibly wrapped, e.g. in a
            ``TimeLimit``).
        task: the task, or its name in :data:`TASKS`.
        reward: "paper" or "env": which reward ``step`` returns.
        reward_params: the paper reward's parameters (None: the task's).
        render: draw real frames (False: all-zero frames, same dynamics, cheaper). With
            ``obs="kinematics"`` the frame goes to ``info["frame"]`` (False: no such key).
        render_mode: None, or "rgb_array": ``render()`` returns the current frame
            ``uint8 [64, 64, 3]``, real even when ``render=False``.
        obs: "frames" (observations are the frames) or "kinematics" (the wrapped env's
            Kinematics observation, flattened to float32 ``[rows * features]``; the env must
            be configured with it, as :func:`create_driving_env` does).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        task: TaskSpec | str,
        *,
        reward: str = "paper",
        reward_params: reward_lib.RewardParams | None = None,
        render: bool = True,
        render_mode: str | None = None,
        obs: str = "frames",
    ) -> None:
        # Recorded first, so that ``spec`` can re-create this wrapper (gymnasium's convention).
        gymnasium.utils.RecordConstructorArgs.__init__(
            self,
            task=task,
            reward=reward,
            reward_params=reward_params,
            render=render,
            render_mode=render_mode,
            obs=obs,
        )
        gymnasium.Wrapper.__init__(self, env)
        task_spec = get_task(task) if isinstance(task, str) else task
        if reward not in REWARD_MODES:
            raise ValueError(f"unknown reward mode {reward!r}; valid modes: {_valid(REWARD_MODES)}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"unknown render_mode {render_mode!r}; valid: None, {_valid(RENDER_MODES)}"
            )
        if obs not in OBS_MODES:
            raise ValueError(f"unknown obs mode {obs!r}; valid modes: {_valid(OBS_MODES)}")
        self.obs_mode = obs
        self.task = task_spec
        self.reward_mode = reward
        self.reward_params = reward_params if reward_params is not None else task_spec.reward_params
        self.render_frames = render
        self._render_mode = render_mode
        self.metadata = {
            "render_modes": list(RENDER_MODES),
            "render_fps": task_spec.policy_frequency,
        }
        self._renderer = FrameRenderer(env.unwrapped, task_spec.render)
        self._scene: reward_lib.Scene | None = None
        self._npc_crashed = 0  # other vehicles crashed after the last step (or reset)
        # The paper reward's arguments on the last step, and whether that step ended the episode:
        # what finish_episode needs to pay the success bonus when a wrapper outside ends it.
        self._last_reward_args: dict[str, Any] | None = None
        self._episode_over = False
        # Set by create_driving_env: the env spec's entry point builds this wrapper, so it is
        # not one of the spec's additional wrappers.
        self._built_by_entry_point = False
        if obs == "kinematics":
            # highway-env's own space is an unbounded Box [rows, features]; normalize + clip
            # keep every feature in [-1, 1] (presence is 0/1, cos_h and sin_h are bounded).
            width = int(np.prod(env.observation_space.shape))
            self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (width,), dtype=np.float32)
        else:
            self.observation_space = gymnasium.spaces.Box(
                0, 255, task_spec.render.shape, dtype=np.uint8
            )
        self.action_space = env.action_space

    @property
    def render_mode(self) -> str | None:
        """None or "rgb_array" (the wrapped highway-env environment never renders itself)."""
        return self._render_mode

    @property
    def spec(self) -> gymnasium.envs.registration.EnvSpec | None:
        """The env spec; lists this wrapper unless the spec's entry point builds it."""
        if self._built_by_entry_point:
            return self.env.spec
        return super().spec

    def _frame(self) -> np.ndarray:
        return self._renderer.render() if self.render_frames else self._renderer.blank()

    def _observe(self, env_obs: Any, info: dict[str, Any]) -> np.ndarray:
        """The observation of this step; in kinematics mode the frame (if drawn) goes to
        ``info["frame"]``, so videos of a state-observation agent still show the road."""
        if self.obs_mode == "frames":
            return self._frame()
        if self.render_frames:
            info["frame"] = self._renderer.render()
        return np.asarray(env_obs, np.float32).reshape(self.observation_space.shape)

    def _ego_info(self) -> dict[str, Any]:
        scene = self._scene
        ego = self.env.unwrapped.vehicle
        npc_crashed = self._npc_crashed = _npc_crashed(self.env.unwrapped)
        return {
            "crashed": bool(ego.crashed),
            "offroad": not bool(ego.on_road),
            "npc_crashed": npc_crashed,
            "npc_crashed_before": npc_crashed,
            "speed": float(ego.speed),
            "forward_speed": float(scene.ego.forward_speed),
            "position": (float(ego.position[0]), float(ego.position[1])),
            "task": self.task.name,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Resets the task; the same seed gives the same scenario (and frame)."""
        env_obs, _ = self.env.reset(seed=seed, options=options)
        self._scene = reward_lib.scene_from_env(self.env.unwrapped)
        self._last_reward_args = None
        self._episode_over = False
        info = self._ego_info()
        info.update(
            progress=0.0,
            lane_change=False,
            reward_env=0.0,
            reward_paper=0.0,
            reward_terms=dict.fromkeys(reward_lib.TERM_NAMES, 0.0),
            success=False,
        )
        return self._observe(env_obs, info), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One policy step (0.2 s)."""
        if self._scene is None:
            raise RuntimeError("call reset() before step()")
        base = self.env.unwrapped
        ego = base.vehicle
        lane_before = ego.lane
        lane_index_before = ego.lane_index
        position_before = np.array(ego.position, dtype=np.float64)
        # The scene after the previous step (or reset) is the scene before this one: the
        # simulator does not move between calls.
        scene_before = self._scene

        env_obs, reward_env, terminated, truncated, _ = self.env.step(action)

        ego = base.vehicle
        scene = self._scene = reward_lib.scene_from_env(base)
        crashed = bool(ego.crashed)
        npc_crashed_before, npc_crashed = self._npc_crashed, _npc_crashed(base)
        self._npc_crashed = npc_crashed
        progress = reward_lib.progress_along_lane(lane_before, position_before, ego.position)
        lane_changed = reward_lib.lane_change_event(
            base.road.network, lane_index_before, ego.lane_index
        )
        smart = lane_changed and reward_lib.is_smart_lane_change(scene_before, self.reward_params)
        last_step = bool(terminated or truncated)
        reward_args = {
            "progress": progress,
            "lane_changed": lane_changed,
            "smart_lane_change": smart,
            "crashed": crashed,
            "env_reward": float(reward_env),
            "params": self.reward_params,
        }
        self._last_reward_args = {"scene": scene, **reward_args}
        self._episode_over = last_step
        reward_paper, terms = reward_lib.paper_reward(scene, last_step=last_step, **reward_args)
        info = {
            "crashed": crashed,
            "offroad": not bool(ego.on_road),
            "npc_crashed": npc_crashed,
            # The count after the previous step (or reset), as with the scene above.
            "npc_crashed_before": npc_crashed_before,
            "speed": float(ego.speed),
            "forward_speed": float(scene.ego.forward_speed),
            "position": (float(ego.position[0]), float(ego.position[1])),
            "task": self.task.name,
            "progress": progress,
            "lane_change": lane_changed,
            "reward_env": float(reward_env),
            "reward_paper": reward_paper,
            "reward_terms": terms,
            "success": last_step and not crashed,
        }
        reward = reward_paper if self.reward_mode == "paper" else float(reward_env)
        return self._observe(env_obs, info), reward, bool(terminated), bool(truncated), info

    def finish_episode(self, reward: float, info: dict[str, Any]) -> tuple[float, dict[str, Any]]:
        """Makes the last step's reward and info those of a last step.

        For a wrapper outside this one that has just ended the episode (a ``TimeLimit``; see
        :class:`EpisodeEnd`). The paper reward gets its success bonus unless the ego crashed and
        ``info["success"]`` is set, exactly as if the wrapped env had ended the episode. A no-op
        when the wrapped env did end it.

        Args:
            reward: the reward of the last step, as returned by ``step``.
            info: the info of the last step (not modified).

        Returns:
            ``(reward, info)`` of the last step.
        """
        if self._episode_over or self._last_reward_args is None:
            return reward, info
        self._episode_over = True
        reward_paper, terms = reward_lib.paper_reward(**self._last_reward_args, last_step=True)
        info = {
            **info,
            "reward_paper": reward_paper,
            "reward_terms": terms,
            "success": not self._last_reward_args["crashed"],
        }
        return (reward_paper if self.reward_mode == "paper" else reward), info

    def render(self) -> np.ndarray | None:
        """The current frame ``uint8 [64, 64, 3]`` if ``render_mode="rgb_array"``, else None.

        Never calls highway-env's own ``render``, which would switch on its (slow) drawing of
        every simulation sub-step.
        """
        if self._render_mode is None:
            gymnasium.logger.warn(
                "render() without a render_mode returns None; make the env with "
                "render_mode='rgb_array' to get frames."
            )
            return None
        return self._renderer.render()

    def close(self) -> None:
        self._renderer.close()
        super().close()


class EpisodeEnd(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """Finishes the episodes that a ``TimeLimit`` between it and a :class:`DrivingEnv` ends.

    On a step that terminates or truncates, hands the reward and info to the
    :class:`DrivingEnv` below (:meth:`DrivingEnv.finish_episode`), which pays the paper reward's
    success bonus and sets ``info["success"]`` if its own env did not end the episode. The
    registered ids list it as an additional wrapper, so gymnasium applies it after the
    ``TimeLimit`` it adds.

    Args:
        env: a wrapped :class:`DrivingEnv` (e.g. ``TimeLimit(DrivingEnv(...))``).
    """

    def __init__(self, env: gymnasium.Env) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self)
        gymnasium.Wrapper.__init__(self, env)
        if not env.has_wrapper_attr("finish_episode"):
            raise ValueError(f"EpisodeEnd needs a DrivingEnv below it, got {env}")

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            reward, info = self.env.get_wrapper_attr("finish_episode")(reward, info)
        return obs, reward, terminated, truncated, info


def create_driving_env(
    task: str,
    *,
    reward: str = "paper",
    action: str = "discrete",
    render: bool = True,
    reward_params: reward_lib.RewardParams | None = None,
    render_mode: str | None = None,
    obs: str = "frames",
    **env_overrides: Any,
) -> DrivingEnv:
    """The registered ids' entry point: ``DrivingEnv(highway-env)``, no time limit.

    ``gymnasium.make`` adds the ``TimeLimit`` and :class:`EpisodeEnd`; use it or
    :func:`make_env` rather than this. Arguments as :func:`make_env`'s.

    Raises:
        ValueError: unknown task, reward mode, action mode, obs mode, render mode or config
            key; continuous actions on a task without them.
    """
    task_spec = get_task(task)
    if obs not in OBS_MODES:
        raise ValueError(f"unknown obs mode {obs!r}; valid modes: {_valid(OBS_MODES)}")
    if reward not in REWARD_MODES:
        raise ValueError(f"unknown reward mode {reward!r}; valid modes: {_valid(REWARD_MODES)}")
    if action not in ACTION_MODES:
        raise ValueError(f"unknown action mode {action!r}; valid modes: {_valid(ACTION_MODES)}")
    if action == "continuous" and not task_spec.continuous_ok:
        ok = [name for name, t in TASKS.items() if t.continuous_ok]
        raise ValueError(
            f"task {task!r} does not support continuous actions ({task_spec.env_id} crashes on 2-D "
            f"continuous actions in highway-env 1.12.1); use action='discrete', or one of "
            f"{_valid(ok)}"
        )
    defaults = _default_env_config(task_spec.env_id)
    reserved = sorted(k for k in env_overrides if k in _RESERVED_KEYS)
    if reserved:
        raise ValueError(
            f"config keys {reserved} are set by make_env (choose the observation with "
            f"obs='frames' or 'kinematics', the action type with action='discrete' or "
            f"'continuous')"
        )
    unknown = sorted(k for k in env_overrides if k not in defaults)
    if unknown:
        valid = sorted(k for k in defaults if k not in _RESERVED_KEYS)
        raise ValueError(
            f"unknown {task_spec.env_id} config keys {unknown}; valid keys: {_valid(valid)}"
        )

    config: dict[str, Any] = dict(task_spec.env_config)
    config["policy_frequency"] = task_spec.policy_frequency
    # Frames are drawn by our renderer, so highway-env's observation is unused (and made free);
    # the kinematics mode reads highway-env's Kinematics observation instead.
    config["observation"] = (
        kinematics_observation_config(task_spec)
        if obs == "kinematics"
        else dict(_CHEAP_OBSERVATION)
    )
    if action == "continuous":
        # Replaces the whole action dict, which is fine on the highway tasks (their default is a
        # bare DiscreteMetaAction); roundabout's target_speeds are kept since it stays discrete.
        config["action"] = {"type": "ContinuousAction"}
    config.update(env_overrides)

    # What gymnasium.make(task_spec.env_id, config=config) would build, without its wrappers and
    # without the warning that -v0 is "out of date" now that highway-env ships -v1 ids (the -v0
    # semantics are deliberate: module docstring). The env's spec is set by gymnasium.make of
    # the hanoiworld id.
    kwargs = {**gymnasium.spec(task_spec.env_id).kwargs, "config": config}
    base = _highway_env_creator(task_spec.env_id)(**kwargs)
    env = DrivingEnv(
        base,
        task,
        reward=reward,
        reward_params=reward_params,
        render=render,
        render_mode=render_mode,
        obs=obs,
    )
    env._built_by_entry_point = True
    return env


# gymnasium.make reads an entry point's render modes from its ``metadata`` and wraps the env for
# "rgb_array_list" (RenderCollection) and "human" (HumanRendering: a pygame window, which shows
# nothing under the offscreen SDL driver this package sets unless the user chose a real one).
create_driving_env.metadata = {"render_modes": list(RENDER_MODES)}  # type: ignore[attr-defined]

_ENTRY_POINT = f"{__name__}:{create_driving_env.__name__}"


def _env_spec(task: TaskSpec) -> gymnasium.envs.registration.EnvSpec:
    return gymnasium.envs.registration.EnvSpec(
        id=gymnasium_id(task.name),
        entry_point=_ENTRY_POINT,
        max_episode_steps=task.max_episode_steps,
        kwargs={"task": task.name},
        additional_wrappers=(EpisodeEnd.wrapper_spec(),),
    )


def register_envs() -> None:
    """Registers ``hanoiworld/<task>`` with gymnasium for every task in :data:`TASKS`.

    Runs when :mod:`hanoiworld_jax.envs` is imported; idempotent (an id already registered
    with the same spec is left alone). The ids' kwargs are :func:`make_env`'s (``reward``,
    ``action``, ``render``, ``reward_params``, ``render_mode``, ``obs`` and highway-env config
    keys); ``gymnasium.make``'s ``max_episode_steps`` replaces the task's step limit.
    """
    registry = gymnasium.envs.registration.registry
    for task in TASKS.values():
        spec = _env_spec(task)
        if registry.get(spec.id) == spec:
            continue
        gymnasium.register(
            id=spec.id,
            entry_point=spec.entry_point,
            max_episode_steps=spec.max_episode_steps,
            kwargs=dict(spec.kwargs),
            additional_wrappers=spec.additional_wrappers,
        )


def make_env(
    task: str,
    *,
    reward: str = "paper",
    action: str = "discrete",
    render: bool = True,
    reward_params: reward_lib.RewardParams | None = None,
    max_episode_steps: int | None = None,
    render_mode: str | None = None,
    obs: str = "frames",
    **env_overrides: Any,
) -> gymnasium.Env:
    """Builds one of :data:`TASKS` as a gymnasium environment.

    The same env as ``gymnasium.make("hanoiworld/<task>", disable_env_checker=True, ...)``
    (module docstring); its ``spec`` re-creates it with ``gymnasium.make(env.spec)``.

    Args:
        task: a key of :data:`TASKS`.
        reward: "paper" (the shaped reward) or "env" (highway-env's own) is what ``step``
            returns; both are in ``info``.
        action: "discrete" (Discrete(5) meta-actions) or "continuous" (Box(-1, 1, (2,))
            [acceleration, steering]; highway tasks only).
        render: True draws frames; False returns all-zero frames (same dynamics, cheaper).
        reward_params: overrides the task's Table 1 column.
        max_episode_steps: overrides the task's TimeLimit (policy steps).
        render_mode: None or "rgb_array" (``render()`` returns the current frame).
        obs: "frames" (uint8 [64, 64, 3]) or "kinematics" (highway-env's Kinematics
            observation, float32 [42] in [-1, 1]: :func:`kinematics_observation_config`; with
            ``render=True`` the frame is in ``info["frame"]``).
        **env_overrides: highway-env config keys of the task's env id, e.g. ``vehicles_count=10``.

    Returns:
        ``EpisodeEnd(TimeLimit(OrderEnforcing(DrivingEnv)))``: observations uint8
        [64, 64, 3] (H, W, C), or float32 [42] with ``obs="kinematics"``.

    Raises:
        ValueError: unknown task, reward mode, action mode, obs mode or config key;
            continuous actions on a task without them; a bad max_episode_steps.
    """
    get_task(task)
    if max_episode_steps is not None and (
        not isinstance(max_episode_steps, int) or max_episode_steps < 1
    ):
        raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
    register_envs()  # a no-op unless TASKS gained a task since the import
    return gymnasium.make(
        gymnasium_id(task),
        max_episode_steps=max_episode_steps,
        disable_env_checker=True,
        reward=reward,
        action=action,
        render=render,
        reward_params=reward_params,
        render_mode=render_mode,
        obs=obs,
        **env_overrides,
    )
