"""Off-screen 64x64 RGB frames from highway-env's own renderer. Host code.

highway-env draws with pygame. Three traps, all handled here:

* ``SDL_VIDEODRIVER=dummy`` makes highway-env's ``EnvViewer`` skip all drawing (all-black
  frames); ``offscreen`` draws into memory without a display. :func:`ensure_offscreen_video`
  sets ``offscreen`` when the variable is unset or ``dummy`` (warning in the latter case). It runs
  when ``hanoiworld_jax.envs`` is imported, before pygame is, and again before each viewer.
* SDL catches SIGTERM (it queues a quit event and the process goes on), so a rendering
  process ignored ``kill``; :func:`ensure_offscreen_video` also sets
  ``SDL_NO_SIGNAL_HANDLERS=1``.
* ``env.render()`` turns on highway-env's auto-rendering of every simulation sub-step, which is
  slow. We never call it: :class:`FrameRenderer` owns a private ``EnvViewer`` and draws once per
  policy step.

Render scale (the choice and why). Frames are drawn at ``size * supersample`` pixels (256x256 by
default) with ``scaling * supersample`` pixels per metre and block-averaged down to ``size``
(64x64). At 64 px a car (5 m x 2 m) is only 6-9 x 2-3 px; drawn directly at that size,
highway-env's 1-px dark outline swallows the body colour and vehicles are black smudges, while
the 4x supersampled frame keeps the ego green, the other vehicles blue and lane markings grey
(see ``docs/contact_sheet.png``). The extra drawing costs little next to the simulation.

* highway / merge: 1.25 px/m, ego at 25 % from the left and vertically centred: a 51 m square
  view, 38 m ahead and 13 m behind the ego's centre, all four highway lanes (16 m) and the merge
  ramp (10.5 m to the ego's right at the start) in view.
* roundabout: 1.0 px/m, ego at [0.5, 0.6] (highway-env's own centring for this task): a 64 m
  square, 38 m ahead, so the ring (outer radius 26 m) comes into view as the ego approaches it.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from typing import Any

import numpy as np


def ensure_offscreen_video() -> None:
    """Sets ``SDL_VIDEODRIVER=offscreen`` unless another real driver was chosen.

    ``dummy`` is replaced (it gives black frames in highway-env) with a warning. Must run before
    pygame initialises its display, i.e. before the first viewer is created.
    """
    driver = os.environ.get("SDL_VIDEODRIVER")
    if driver == "dummy":
        warnings.warn(
            "SDL_VIDEODRIVER=dummy makes highway-env render all-black frames; overriding it with "
            "'offscreen'.",
            RuntimeWarning,
            stacklevel=2,
        )
    if driver in (None, "", "dummy"):
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    # pygame prints a banner on import unless told not to.
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    # SDL's init installs a SIGTERM handler that only queues an SDL_QUIT event, which nothing
    # here reads: after the first rendered frame `kill PID` (or a scheduler's preemption
    # notice, or `timeout`) no longer stopped a training run. Python's default (terminate)
    # stays; a run's checkpoints survive a kill by design (hanoiworld_jax.checkpoint).
    os.environ.setdefault("SDL_NO_SIGNAL_HANDLERS", "1")


@dataclasses.dataclass(frozen=True)
class RenderSpec:
    """How observation frames are drawn."""

    size: int = 64
    """Side (px) of the square output frame."""
    scaling: float = 1.25
    """Pixels per metre in the output frame."""
    centering: tuple[float, float] = (0.25, 0.5)
    """Ego position as a fraction of the frame (x from the left, y from the top)."""
    supersample: int = 4
    """Draw at this multiple of ``size`` and block-average down (anti-aliasing); 1 disables."""

    def __post_init__(self) -> None:
        if self.size < 8:
            raise ValueError(f"size must be >= 8 px, got {self.size}")
        if self.scaling <= 0:
            raise ValueError(f"scaling must be > 0 px/m, got {self.scaling}")
        if len(self.centering) != 2 or not all(0.0 <= c <= 1.0 for c in self.centering):
            raise ValueError(f"centering must be two fractions in [0, 1], got {self.centering}")
        if self.supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {self.supersample}")

    @property
    def field_of_view(self) -> float:
        """Side of the viewed square (m)."""
        return self.size / self.scaling

    @property
    def shape(self) -> tuple[int, int, int]:
        """Frame shape (H, W, C)."""
        return (self.size, self.size, 3)


class FrameRenderer:
    """Draws ego-centred top-down frames of one highway-env environment.

    Args:
        env: the unwrapped highway-env environment (``env.unwrapped``).
        spec: frame size and scale.
    """

    def __init__(self, env: Any, spec: RenderSpec) -> None:
        self._env = env
        self.spec = spec
        self._viewer = None

    def _make_viewer(self) -> Any:
        ensure_offscreen_video()
        # Imported here so that pygame is first imported after the video driver is set.
        from highway_env.envs.common.graphics import EnvViewer

        side = self.spec.size * self.spec.supersample
        config = dict(self._env.config)
        config.update(
            screen_width=side,
            screen_height=side,
            scaling=self.spec.scaling * self.spec.supersample,
            centering_position=list(self.spec.centering),
            offscreen_rendering=True,
        )
        viewer = EnvViewer(self._env, config)
        if not viewer.enabled:
            raise RuntimeError(
                "highway-env's viewer is disabled (SDL_VIDEODRIVER=dummy): frames would be black. "
                "Set SDL_VIDEODRIVER=offscreen before pygame initialises."
            )
        return viewer

    def render(self) -> np.ndarray:
        """The current frame.

        Returns:
            frame: [size, size, 3] uint8 (H, W, C).
        """
        if self._viewer is None:
            self._viewer = self._make_viewer()
        self._viewer.display()
        image = self._viewer.get_image()  # [H*ss, W*ss, 3] uint8
        ss, n = self.spec.supersample, self.spec.size
        if ss > 1:
            blocks = image.reshape(n, ss, n, ss, 3).astype(np.uint16)
            image = ((blocks.sum(axis=(1, 3)) + ss * ss // 2) // (ss * ss)).astype(np.uint8)
        return np.ascontiguousarray(image)

    def blank(self) -> np.ndarray:
        """An all-zero frame of the same shape, for ``render=False``."""
        return np.zeros(self.spec.shape, dtype=np.uint8)

    def close(self) -> None:
        """Drops the viewer.

        ``EnvViewer.close`` calls ``pygame.quit()``, which would stop every other environment
        rendering in this process, so we only release our reference.
        """
        self._viewer = None
