"""One override mechanism for every command line: ``section.field=value``, typed from the
annotations of the config tree (:mod:`ctmvs_jax.config`).

``train.py --set ...``, ``eval.py --set ...`` and :func:`ctmvs_jax.demo.run_demo`'s list all go
through :func:`apply_overrides`:

- the key names a section of :class:`~ctmvs_jax.config.Config` (``model``, ``data``, ``optim``,
  ``loss``, ``train``, ``fusion``, ``eval``) and one of its fields; an unknown one is an
  :class:`OverrideError` listing the valid names. The optimiser's and the loss's fields were
  ``train.*`` before they had their own sections; ``train.lr`` etc. still work
  (:data:`ctmvs_jax.config.MOVED_TRAIN_FIELDS`);
- the value is parsed by the field's annotation, not guessed from the current value: ``int``,
  ``float``, ``bool`` (true/false/yes/no/on/off/1/0), ``str`` (taken as written:
  ``data.train_list=123`` is the file ``"123"``), ``X | None`` (``none`` / ``null``),
  ``Literal[...]``, tuples (``(32,16,8)``, ``[32, 16, 8]`` or ``32,16,8``; nested ones as Python
  literals). A value that does not parse names the field and the expected type;
- the new section is built, so its range checks run (:class:`~ctmvs_jax.config.ConfigError`).

:func:`fields_help` lists every field with its type, value and docstring (the ``--help`` of the
CLIs); :func:`config_from_dict` reads a stored ``dataclasses.asdict(Config)`` back (a run's
``meta["config"]``), typed the same way.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import re
import textwrap
import types
import typing
from typing import Any, Iterable, Literal, Mapping, Union

from ctmvs_jax.config import (MOVED_TRAIN_FIELDS, SECTIONS, Config, ConfigError,
                              upgrade_config_dict)

__all__ = ["OverrideError", "field_types", "field_docs", "describe_type", "coerce", "parse_value",
           "resolve_key", "apply_overrides", "config_from_dict", "fields_help"]

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
_NONE = ("none", "null")


class OverrideError(ConfigError):
    """An override that names no field, or whose value does not have the field's type."""


# ----------------------------------------------------------------------------------------------
# The annotations and docstrings of a section
# ----------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def field_types(cls: type) -> dict[str, Any]:
    """``{field: resolved annotation}`` of a config dataclass."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """``{field: text}`` from the ``Attributes:`` section of the class docstring (one entry per
    ``name: text`` line, continuation lines indented deeper; ``a / b: text`` documents both)."""
    doc = textwrap.dedent("\n".join((cls.__doc__ or "").splitlines()[1:]))
    lines = doc.splitlines()
    docs: dict[str, str] = {}
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:")
    except StopIteration:
        return docs
    names: list[str] = []
    entry_indent = None
    for line in lines[start + 1:]:
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        if entry_indent is None:
            entry_indent = indent
        if indent < entry_indent:
            break
        match = re.match(r"([\w ,/]+?):\s+(.*)", line.strip())
        if indent == entry_indent and match:
            names = [n.strip() for n in re.split(r"[/,]", match.group(1)) if n.strip()]
            for name in names:
                docs[name] = match.group(2)
        elif names:
            for name in names:
                docs[name] += " " + line.strip()
    return docs


def _is_union(annotation) -> bool:
    return typing.get_origin(annotation) in (Union, types.UnionType)


def describe_type(annotation) -> str:
    """The annotation as written in the config: ``int``, ``float | None``, ``tuple[int, ...]``,
    ``Literal['self', 'cross']`` ... ."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if _is_union(annotation):
        return " | ".join("None" if a is type(None) else describe_type(a) for a in args)
    if origin is Literal:
        return "Literal[" + ", ".join(repr(a) for a in args) + "]"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"tuple[{describe_type(args[0])}, ...]"
        return "tuple[" + ", ".join(describe_type(a) for a in args) + "]"
    return getattr(annotation, "__name__", str(annotation))


# ----------------------------------------------------------------------------------------------
# Values by annotation
# ----------------------------------------------------------------------------------------------

def coerce(value: Any, annotation, where: str) -> Any:
    """``value`` (a Python / JSON value: lists for tuples) as ``annotation``; :class:`OverrideError`
    naming ``where`` and the expected type when it is not one."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)

    def fail():
        raise OverrideError(f"{where}={value!r}: expected {describe_type(annotation)}")

    if _is_union(annotation):
        if value is None and type(None) in args:
            return None
        for member in (a for a in args if a is not type(None)):
            try:
                return coerce(value, member, where)
            except OverrideError:
                continue
        fail()
    if origin is Literal:
        if value not in args:
            fail()
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            fail()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            fail()
        return tuple(coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if annotation is bool:
        if not isinstance(value, bool):
            fail()
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            fail()
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail()
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            fail()
        return value
    raise TypeError(f"{where}: unsupported annotation {annotation!r}")


def _literal(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return text


def parse_value(text: str, annotation, where: str) -> Any:
    """The command-line text of a field, parsed by its annotation (see the module docstring)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    text = text.strip()
    if _is_union(annotation):
        if type(None) in args and text.lower() in _NONE:
            return None
        members = [a for a in args if a is not type(None)]
        for member in members:
            try:
                return parse_value(text, member, where)
            except OverrideError:
                continue
        raise OverrideError(f"{where}={text!r}: expected {describe_type(annotation)}")
    if annotation is str:
        return text
    if annotation is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise OverrideError(f"{where}={text!r}: expected bool (true or false)")
    if annotation is int:
        try:
            return int(text)
        except ValueError:
            raise OverrideError(f"{where}={text!r}: expected int") from None
    if annotation is float:
        try:
            return float(text)
        except ValueError:
            raise OverrideError(f"{where}={text!r}: expected float") from None
    if origin is Literal:
        value = _literal(text) if text[:1] in "'\"" else text
        return coerce(value, annotation, where)
    if origin is tuple:
        value = _literal(text)
        if isinstance(value, str):  # a,b,c without brackets (or words: self,cross)
            value = [_literal(part.strip()) for part in text.strip("()[]").split(",")
                     if part.strip()]
        elif not isinstance(value, (list, tuple)):
            value = [value]
        try:
            return coerce(value, annotation, where)
        except OverrideError:
            raise OverrideError(f"{where}={text!r}: expected {describe_type(annotation)}") from None
    raise TypeError(f"{where}: unsupported annotation {annotation!r}")


# ----------------------------------------------------------------------------------------------
# Overrides on the tree
# ----------------------------------------------------------------------------------------------

def _section_fields(section: str) -> list[str]:
    return [f.name for f in dataclasses.fields(SECTIONS[section])]


def resolve_key(key: str) -> tuple[str, str]:
    """``"section.field"`` -> ``(section, field)``; the old ``train.<optimiser or loss field>``
    spellings resolve to their sections. :class:`OverrideError` lists the valid names."""
    parts = key.strip().split(".")
    if len(parts) != 2 or parts[0] not in SECTIONS:
        raise OverrideError(f"override key {key.strip()!r}: expected section.field with a section "
                            f"of {', '.join(SECTIONS)}")
    section, name = parts
    if section == "train" and name in MOVED_TRAIN_FIELDS:
        return MOVED_TRAIN_FIELDS[name], name
    names = _section_fields(section)
    if name not in names:
        raise OverrideError(f"override key {key.strip()!r}: {SECTIONS[section].__name__} has no "
                            f"field {name!r} (fields: {', '.join(names)})")
    return section, name


def apply_overrides(config: Config, overrides: Iterable[str]) -> Config:
    """``config`` with ``section.field=value`` overrides applied in order, e.g.
    ``model.ndepths=(32,16,8)``, ``optim.lr=5e-4``, ``fusion.thres_view=3``.

    Raises :class:`OverrideError` (unknown key, wrong type) or
    :class:`~ctmvs_jax.config.ConfigError` (a value outside its range), one line each.
    """
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise OverrideError(f"override {item!r}: expected section.field=value")
        section, name = resolve_key(key)
        cls = SECTIONS[section]
        value = parse_value(text, field_types(cls)[name], f"{section}.{name}")
        config = dataclasses.replace(config, **{section: dataclasses.replace(
            getattr(config, section), **{name: value})})
    return config


def config_from_dict(stored: Mapping[str, Any], *, strict: bool = True) -> Config:
    """A :class:`Config` from ``dataclasses.asdict`` output (JSON: lists for tuples), old layouts
    upgraded (:func:`ctmvs_jax.config.upgrade_config_dict`). Missing fields take the defaults;
    unknown ones are an :class:`OverrideError` when ``strict``, else dropped."""
    stored = upgrade_config_dict(stored)
    sections = {}
    for section, cls in SECTIONS.items():
        values = dict(stored.get(section, {}))
        types_ = field_types(cls)
        unknown = sorted(set(values) - set(types_))
        if unknown and strict:
            raise OverrideError(f"stored config: {cls.__name__} has no field(s) "
                                f"{', '.join(unknown)} (fields: {', '.join(types_)})")
        sections[section] = cls(**{name: coerce(value, types_[name], f"{section}.{name}")
                                   for name, value in values.items() if name in types_})
    return Config(name=str(stored.get("name", Config.name)), **sections)


def fields_help(config: Config | None = None, sections: Iterable[str] | None = None,
                width: int = 100) -> str:
    """Every field as ``section.field (type) = value`` and its docstring, for ``--help``.

    ``config`` gives the shown values (default: the defaults of :class:`Config`)."""
    config = config or Config()
    lines = []
    for section in sections or SECTIONS:
        cls = SECTIONS[section]
        lines.append(f"{section}.* ({cls.__name__}):")
        docs, types_ = field_docs(cls), field_types(cls)
        for name in types_:
            value = getattr(getattr(config, section), name)
            lines.append(f"  {section}.{name} ({describe_type(types_[name])}) = {value!r}")
            lines.extend(textwrap.wrap(docs.get(name, ""), width, initial_indent=" " * 6,
                                       subsequent_indent=" " * 6))
    if MOVED_TRAIN_FIELDS and "train" in (sections or SECTIONS):
        old = ", ".join(f"train.{n} -> {s}.{n}" for n, s in MOVED_TRAIN_FIELDS.items())
        lines.extend(textwrap.wrap(f"Older spellings still accepted: {old}.", width))
    return "\n".join(lines)
