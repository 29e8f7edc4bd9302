"""The loss registries' extension point (device world): user terms as pure functions.

Three registries of named losses can be extended or edited without touching the package:

- world model (built-ins ``decoder``, ``reward``, ``continuation``, ``dynamics``,
  ``representation``; scales ``WorldModelLossScales``): a term receives a
  :class:`~hanoiworld_jax.losses.world_model.WorldModelLossInputs` and returns ``[B, T]``.
- actor-critic (``actor``, ``critic``, ``slow_critic``; ``ActorCriticLossScales``): a
  :class:`~hanoiworld_jax.losses.actor_critic.ActorCriticLossInputs` -> ``[N, H]`` (N = B*T
  imagination starts, H the horizon).
- encoder head (``align``, ``var``, ``cov``; ``EncoderLossScales``): a
  :class:`~hanoiworld_jax.losses.jepa.EncoderLossInputs` -> ``[]`` or ``[B]`` (the built-ins
  are batch statistics, scalars; a per-sample ``[B]`` is averaged).

A term is a :class:`LossTerm`: a pure function of that container (data to data: it never calls
a network) plus its scale. It is reduced exactly like the built-ins (the mean over its
elements), multiplied by its scale, added to the registry's total, and logged as
``loss/<name>`` (unweighted, as the built-ins are). Its gradient reaches whatever parameters
the container's fields depend on (each container says which).

Terms are passed by name where the step is built: ``make_agent(..., world_model_losses=...,
actor_critic_losses=...)`` for the RSSM agents (:mod:`hanoiworld_jax.agents.hanoiworld`,
:mod:`~hanoiworld_jax.agents.dreamerv3`; stored on the agent, read by ``make_train_step``) and
``make_head_step(..., losses=...)`` for the encoder head (:mod:`hanoiworld_jax.encoder.steps`).
A new name adds a term; the name of a built-in is an error unless the term says
``replace=True``, in which case it takes the built-in's place (and its scale replaces the
config's). Every check here runs when the agent or step is built, not when it is traced; the
only trace-time check is the shape of a term's output.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax

Array = jax.Array

_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*")


@dataclasses.dataclass(frozen=True)
class LossTerm:
    """One user loss: a pure function of a registry's inputs container, and its scale.

    Attributes:
        fn: ``inputs -> loss`` (see the module docstring for each registry's container and
            output shape). Pure and jittable; closures over constants are fine.
        scale: the term's weight in the total, finite and >= 0 (0 logs it without training on
            it). Required: there is no default weight.
        replace: True to replace the built-in term of the same name (its scale then replaces
            the config's); False (the default) makes such a name clash an error.
    """

    fn: Callable[[Any], Array]
    scale: float
    replace: bool = False

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError(f"LossTerm.fn must be a function inputs -> loss, got {self.fn!r}")
        try:
            hash(self.fn)
        except TypeError:
            raise ValueError(
                f"LossTerm.fn must be hashable (the agent holding it is a static jit argument); "
                f"got {type(self.fn).__name__}: pass a function or functools.partial"
            ) from None
        if self.scale is None or isinstance(self.scale, bool):
            raise ValueError(
                f"LossTerm.scale is required (a finite float >= 0), got {self.scale!r}: "
                "write LossTerm(fn, scale=0.1)"
            )
        try:
            scale = float(self.scale)
        except (TypeError, ValueError):
            raise ValueError(
                f"LossTerm.scale must be a finite float >= 0, got {self.scale!r}"
            ) from None
        if not math.isfinite(scale) or scale < 0.0:
            raise ValueError(f"LossTerm.scale must be a finite float >= 0, got {self.scale!r}")
        object.__setattr__(self, "scale", scale)
        if not isinstance(self.replace, bool):
            raise ValueError(f"LossTerm.replace must be True or False, got {self.replace!r}")


LossTerms = tuple[tuple[str, LossTerm], ...]
"""Resolved terms in order: ``((name, term), ...)``, hashable (agents are static jit args)."""


def scale_names(scales: Any) -> list[str]:
    """The names of a scales dataclass's fields, or of a ``{name: scale}`` mapping's keys."""
    if isinstance(scales, Mapping):
        return list(scales)
    return [field.name for field in dataclasses.fields(scales)]


def scale_values(scales: Any) -> dict[str, float]:
    """``{name: scale}`` of a scales dataclass (e.g. ``WorldModelLossScales``) or mapping."""
    if isinstance(scales, Mapping):
        return dict(scales)
    return {name: getattr(scales, name) for name in scale_names(scales)}


def resolve_loss_terms(
    terms: Mapping[str, LossTerm] | Iterable[tuple[str, LossTerm]] | None,
    *,
    registry: str,
    argument: str,
    builtin: Iterable[str],
    reserved: Mapping[str, str] | None = None,
) -> LossTerms:
    """Checks user terms against a registry; the build-time half of the extension point.

    Args:
        terms: ``{name: LossTerm}`` (or already resolved pairs); None or empty: no change.
        registry: the registry's name for messages ("world-model", "actor-critic", ...).
        argument: the argument that carried ``terms``, for messages.
        builtin: the registry's built-in names (its scales dataclass's fields).
        reserved: names that are not free, each with the reason (e.g. another registry's
            metric of the same train step).

    Returns:
        The terms as ``((name, term), ...)`` in the order given.

    Raises:
        ValueError: a value that is not a :class:`LossTerm` (e.g. a bare function, which has
            no scale), a name that is not a metric-safe string, a reserved name, a built-in's
            name without ``replace=True``, or ``replace=True`` on a name with no built-in.
    """
    if terms is None:
        return ()
    pairs = list(terms.items()) if isinstance(terms, Mapping) else list(terms)
    builtin = list(builtin)
    reserved = dict(reserved or {})
    seen: set[str] = set()
    resolved = []
    for pair in pairs:
        if not (isinstance(pair, tuple) and len(pair) == 2):
            raise ValueError(f"{argument} must map names to LossTerm(fn, scale), got {terms!r}")
        name, term = pair
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise ValueError(
                f"{registry} loss name {name!r} in {argument} must be a non-empty string of "
                "letters, digits, '_', '.' or '-' (it becomes the metric loss/<name>)"
            )
        if name in seen:
            raise ValueError(f"{registry} loss {name!r} is given twice in {argument}")
        seen.add(name)
        if not isinstance(term, LossTerm):
            raise ValueError(
                f"{registry} loss {name!r} in {argument} must be a LossTerm(fn, scale), got "
                f"{type(term).__name__}: every term needs a scale, e.g. "
                f"{argument}={{{name!r}: LossTerm(fn, scale=0.1)}}"
            )
        if name in reserved:
            raise ValueError(
                f"{registry} loss {name!r} in {argument} clashes with {reserved[name]}; "
                "choose another name"
            )
        if name in builtin and not term.replace:
            raise ValueError(
                f"{registry} loss {name!r} in {argument} clashes with the built-in {registry} "
                f"term {name!r} (built-ins: {builtin}); to replace the built-in pass "
                f"LossTerm(fn, scale, replace=True), or give the extra term another name"
            )
        if term.replace and name not in builtin:
            raise ValueError(
                f"{registry} loss {name!r} in {argument} has replace=True but there is no "
                f"built-in {registry} term {name!r} to replace (built-ins: {builtin}); drop "
                "replace=True to add it as an extra term"
            )
        resolved.append((name, term))
    return tuple(resolved)


def extend_registry(
    losses: Mapping[str, Callable[..., Array]],
    scales: Any,
    terms: LossTerms,
    adapt: Callable[[str, LossTerm], Callable[..., Array]],
) -> tuple[dict[str, Callable[..., Array]], dict[str, float]]:
    """The built-in registry with user terms substituted and appended.

    Built-ins keep their order (a replaced one keeps its place), extras follow in the order
    given, so the total sums the same terms in the same order as without them.

    Args:
        losses: the built-in ``{name: loss_fn}``.
        scales: its scales dataclass (field names equal ``losses``'s keys).
        terms: from :func:`resolve_loss_terms`.
        adapt: ``(name, term) -> loss_fn`` with the built-ins' signature (it closes over the
            inputs container and checks the output's shape).

    Returns:
        ``({name: loss_fn}, {name: scale})`` with equal keys.
    """
    fns = dict(losses)
    weights = scale_values(scales)
    for name, term in terms:
        fns[name] = adapt(name, term)
        weights[name] = term.scale
    return fns, weights


def check_term_output(registry: str, name: str, value: Array, shapes: Iterable[tuple]) -> Array:
    """The term's output if its shape is one of ``shapes``, else a ValueError (at trace time)."""
    shapes = [tuple(shape) for shape in shapes]
    if tuple(value.shape) not in shapes:
        want = " or ".join(str(list(shape)) for shape in shapes)
        raise ValueError(
            f"{registry} loss {name!r} returned shape {list(value.shape)}; it must return {want}"
        )
    return value


__all__ = [
    "LossTerm",
    "LossTerms",
    "check_term_output",
    "extend_registry",
    "resolve_loss_terms",
    "scale_names",
    "scale_values",
]
