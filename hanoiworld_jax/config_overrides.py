"""Command-line overrides of nested, frozen config dataclasses (host).

A preset (``agent_config("quick")``) is a frozen dataclass tree. :func:`overrides_class` makes
its mirror: the same field names and nesting, every leaf ``T | None = None``, so that tyro
parses ``--agent-config.actor-critic.actor-lr 3e-4`` into it with every flag's ``--help``
taken from the original field's docstring. :func:`apply_overrides` then replaces exactly the
leaves that were given, and the preset's own ``__post_init__`` checks the result (a bad value
is a ``ValueError`` naming the field). :func:`given` lists what was set, for ``config.json``
and the run's log.

A field left at ``None`` means "the preset's value"; no config field of ours takes ``None``
as a real value, so the two cannot be confused.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import textwrap
import typing
from collections.abc import Mapping
from typing import Annotated, Any

OVERRIDES_SUFFIX = "Overrides"


def _field_docstrings(cls: type) -> dict[str, str]:
    """``{field: docstring}`` of a dataclass whose fields are documented the project's way (a
    string literal right after the annotated assignment)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for node, following in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


@functools.cache
def overrides_class(cls: type) -> type:
    """The overrides mirror of the frozen dataclass ``cls`` (cached: one class per config).

    Leaf fields become ``T | None = None`` with ``--help`` "<docstring> (default: the
    preset's value)"; nested config fields become their own mirror, defaulting to "nothing set".
    """
    import tyro

    hints = typing.get_type_hints(cls)
    docs = _field_docstrings(cls)
    fields: list[tuple[str, Any, Any]] = []
    for field in dataclasses.fields(cls):
        tp = hints[field.name]
        doc = docs.get(field.name, "")
        if _is_config(tp):
            sub = overrides_class(tp)
            fields.append(
                (
                    field.name,
                    Annotated[sub, tyro.conf.arg(help=doc or None)],
                    dataclasses.field(default=sub()),
                )
            )
        else:
            hint = "(default: the preset's value)"
            fields.append(
                (
                    field.name,
                    Annotated[tp | None, tyro.conf.arg(help=doc or None, help_behavior_hint=hint)],
                    dataclasses.field(default=None),
                )
            )
    made = dataclasses.make_dataclass(cls.__name__ + OVERRIDES_SUFFIX, fields, frozen=True)
    made.__module__ = __name__
    made.__doc__ = f"Overrides of {cls.__name__} (every field: None = the preset's value)."
    made.target = cls  # type: ignore[attr-defined]
    return made


def _check_overrides(overrides: Any) -> type:
    target = getattr(type(overrides), "target", None)
    if target is None:
        raise TypeError(f"{type(overrides).__name__} is not an overrides_class instance")
    return target


def apply_overrides(base: Any, overrides: Any) -> Any:
    """``base`` with every leaf that ``overrides`` sets replaced (nested configs recursively).

    Raises:
        ValueError: the result fails the config's own checks (the message names the field),
            or ``overrides`` mirrors another config class than ``base``'s.
    """
    target = _check_overrides(overrides)
    if not isinstance(base, target):
        raise ValueError(
            f"{type(overrides).__name__} overrides {target.__name__}, not {type(base).__name__}"
        )
    changes: dict[str, Any] = {}
    for field in dataclasses.fields(overrides):
        value = getattr(overrides, field.name)
        if value is None:
            continue
        if dataclasses.is_dataclass(value) and hasattr(type(value), "target"):
            if given(value):
                changes[field.name] = apply_overrides(getattr(base, field.name), value)
        else:
            changes[field.name] = value
    return dataclasses.replace(base, **changes) if changes else base


def given(overrides: Any, prefix: str = "") -> dict[str, Any]:
    """``{"actor_critic.actor_lr": 3e-4, ...}``: the leaves ``overrides`` sets, dotted."""
    _check_overrides(overrides)
    out: dict[str, Any] = {}
    for field in dataclasses.fields(overrides):
        value = getattr(overrides, field.name)
        if value is None:
            continue
        if dataclasses.is_dataclass(value) and hasattr(type(value), "target"):
            out.update(given(value, f"{prefix}{field.name}."))
        else:
            out[f"{prefix}{field.name}"] = value
    return out


def overrides_from_dict(cls: type, data: Mapping[str, Any] | None) -> Any:
    """Rebuilds an overrides instance of config class ``cls`` from its ``config.json`` form
    (nested dicts, as :func:`hanoiworld_jax.logging.config_to_dict` writes it).

    Raises:
        ValueError: a key that is not a field of ``cls`` (the file was written by another
            version, or edited by hand).
    """
    made = overrides_class(cls)
    if not data:
        return made()
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {unknown}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        if value is None:
            continue
        tp = hints[name]
        if _is_config(tp):
            values[name] = overrides_from_dict(tp, value)
        elif isinstance(value, list):
            values[name] = tuple(value)
        else:
            values[name] = value
    return made(**values)


__all__ = ["apply_overrides", "given", "overrides_class", "overrides_from_dict"]
