"""A toy env whose process dies once, for the Ray fault tests (``module:callable`` task).

``tests.distributed.crashing_env:make`` builds the contextual bandit of
:mod:`hanoiworld_jax.envs.toy`; while the plan file :data:`PLAN` names a marker path that does
not exist yet, the env's process exits (``os._exit``, as a segfault or an OOM kill would end it)
at its ``at_step``-th step, after creating the marker, so exactly one process dies per plan.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import gymnasium

from hanoiworld_jax.envs.toy import ContextualBandit

PLAN = Path(tempfile.gettempdir()) / "hanoiworld-ray-crash-plan.json"
"""{"marker": path, "at_step": n}; absent: the env never crashes."""


class CrashOnce(gymnasium.Wrapper):
    def __init__(self, env: gymnasium.Env) -> None:
        super().__init__(env)
        self.steps = 0
        self.plan = json.loads(PLAN.read_text()) if PLAN.exists() else None

    def step(self, action):
        self.steps += 1
        plan = self.plan
        if plan is not None and self.steps >= plan["at_step"]:
            marker = Path(plan["marker"])
            try:
                fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                self.plan = None  # another process already died for this plan
            else:
                os.close(fd)
                os._exit(1)
        return self.env.step(action)


def make() -> gymnasium.Env:
    return CrashOnce(ContextualBandit(n_actions=3, steps=4))
