"""Dataclass configs as the single source of the CLI, its help text and saved run configs.

A config is a ``@dataclass`` whose fields carry a docstring: a string literal on the line
after the field (the PEP 257 "attribute docstring" form)::

    @dataclass
    class SynthConfig:
        \"\"\"Generate the built-in synthetic scene.\"\"\"   # -> the command's description
        out_dir: Path
        \"\"\"Folder to write the scene to.\"\"\"            # -> the help of the positional OUT_DIR
        width: int = 128
        \"\"\"Image width in pixels.\"\"\"                   # -> the help of --width

Fields without a default become positional arguments; the others become ``--kebab-case``
options (the snake_case spelling is accepted too), except those declared
A config class may define ``default_text(name) -> str | None`` (a classmethod): the help's
"(default: ...)" of a field whose default is ``None`` because it is filled in later (per preset
and mode in ``TrainConfig``), so ``--help`` says what it really resolves to.
``field(default=..., metadata={"positional": True})``: optional positionals (``nargs="?"``).  ``bool`` fields get ``--x/--no-x``;
``Literal[...]`` fields get choices; ``Optional[T]`` accepts the word ``none``;
``tuple[float, ...]`` fields take several values.

Ranges live on the field too: ``field(default=20, metadata={"min": 1})`` (``min`` / ``max``
inclusive, ``gt`` / ``lt`` exclusive; ``exists`` for an input path that must be there).  They are shown in the help and checked by
:func:`validate_config` before a command does any work; a config class may add cross-field
checks in a ``check(self)`` method.  Every float option must be finite.  A bad value raises
:class:`OptionError`, whose message names the option, the value and what is allowed.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin


class OptionError(ValueError):
    """An option value is outside what the command accepts (a usage error: exit code 2)."""


def option_name(name: str) -> str:
    """The command-line spelling of a field: ``log_every`` -> ``--log-every``."""
    return f"--{name.replace('_', '-')}"


def range_text(meta: Any) -> str:
    """Human text of a field's range metadata, e.g. ``>= 1`` or ``> 0 and <= 4`` ('' if none)."""
    parts = []
    for key, op in (("min", ">="), ("gt", ">"), ("max", "<="), ("lt", "<")):
        if key in meta:
            parts.append(f"{op} {meta[key]}")
    return " and ".join(parts)


def check_value(name: str, value: Any, meta: Any, *, label: str | None = None, paths: bool = True) -> None:
    """Raise :class:`OptionError` if ``value`` breaks the range in ``meta`` (or is a non-finite float)."""
    import math

    if value is None or isinstance(value, bool):
        return
    label = label or option_name(name)
    values = value if isinstance(value, (tuple, list)) else (value,)
    for v in values if paths and meta.get("exists") else ():
        if not Path(v).expanduser().exists():
            raise OptionError(f"{label} {v}: no such file or folder; check the path")
    for v in values:
        if isinstance(v, float) and not math.isfinite(v) and not meta.get("allow_nonfinite"):
            raise OptionError(f"{label} {v}: must be a finite number")
        if not isinstance(v, (int, float)):
            continue
        bad = (("min" in meta and v < meta["min"]) or ("max" in meta and v > meta["max"])
               or ("gt" in meta and v <= meta["gt"]) or ("lt" in meta and v >= meta["lt"]))
        if bad:
            raise OptionError(f"{label} {_fmt(value)}: must be {range_text(meta)}")


def validate_config(cfg: Any, *, paths: bool = True) -> None:
    """Check every field of ``cfg`` against its range metadata, then ``cfg.check()`` if defined.

    Raises :class:`OptionError` naming the first bad option.  Runs before any data is loaded
    or any file is written (``dpges.cli.main`` calls it), so a bad option never costs work.
    ``paths=False`` skips the input-path (``exists``) checks and ``check()``: ranges only."""
    for f in dataclasses.fields(cfg):
        if f.init and not f.name.startswith("_"):
            positional = f.metadata.get("positional") or (
                f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
            check_value(f.name, getattr(cfg, f.name), f.metadata, label=f.name.upper() if positional else None,
                        paths=paths)
    # cross-field rules: ``check`` (raises OptionError), or an older ``validate`` whose
    # ValueErrors (SynthError, ...) are usage errors too
    check = getattr(cfg, "check", None) or getattr(cfg, "validate", None)
    if paths and callable(check):
        try:
            check()
        except OptionError:
            raise
        except ValueError as exc:
            raise OptionError(str(exc)) from None


def field_docs(cls: type) -> dict[str, str]:
    """Map field name -> the string literal that follows it in the class body (and its bases)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            src = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        tree = ast.parse(src)
        body = next((n.body for n in ast.walk(tree) if isinstance(n, ast.ClassDef) and n.name == klass.__name__), [])
        for node, nxt in zip(body, body[1:] + [None]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(getattr(nxt, "value", None), ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = inspect.cleandoc(nxt.value.value)
    return docs


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _converter(tp: Any, optional: bool):
    def conv(text: str):
        if optional and text.lower() == "none":
            return None
        return tp(text)

    conv.__name__ = getattr(tp, "__name__", "value")
    return conv


def add_dataclass_arguments(parser: argparse.ArgumentParser, cls: type, skip: tuple[str, ...] = ()) -> None:
    """Add one argument per field of the dataclass ``cls`` to ``parser`` (except those in ``skip``,
    which the caller sets itself)."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if not f.init or f.name.startswith("_") or f.name in skip:
            continue
        tp, optional = _unwrap_optional(hints[f.name])
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        )
        help_text = docs.get(f.name, "")
        if range_text(f.metadata):
            help_text = f"{help_text} [{range_text(f.metadata)}]"
        kw: dict[str, Any] = {"help": help_text}
        origin = get_origin(tp)
        if tp is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif origin is Literal:
            choices = list(get_args(tp))
            kw["choices"] = choices
            kw["type"] = type(choices[0])
        elif origin in (tuple, list):
            inner = get_args(tp)[0] if get_args(tp) else str
            kw["type"] = inner
            kw["nargs"] = "+"
        elif tp in (int, float, str, Path):
            kw["type"] = _converter(tp, optional)
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported config type {tp!r}")
        if has_default:
            # SUPPRESS: an option not given is absent from the namespace, so the config knows
            # which options the user gave (``given_options``); the default comes from the class
            kw["default"] = argparse.SUPPRESS
            resolved = getattr(cls, "default_text", None)
            resolved = resolved(f.name) if resolved is not None and default is None else None
            if resolved:  # filled in later (preset, mode, dataset): say how, not "None"/"off"
                kw["help"] = f"{help_text} (default: {resolved})"
            elif kw["help"] is not None and default is not None and tp is not bool:
                kw["help"] = f"{help_text} (default: {_fmt(default)})"
            elif tp is bool:
                kw["help"] = f"{help_text} (default: {'on' if default else 'off' if default is not None else 'decided by the other options'})"
            if f.metadata.get("positional"):
                kw.pop("action", None)
                kw["default"] = default  # argparse feeds SUPPRESS through a positional's type
                parser.add_argument(f.name, metavar=f.name.upper(), nargs="?", **kw)
                continue
            names = [f"--{f.name.replace('_', '-')}"]
            if "_" in f.name and tp is not bool:
                names.append(f"--{f.name}")
            parser.add_argument(*names, dest=f.name, **kw)
        else:
            kw.pop("default", None)
            parser.add_argument(f.name, metavar=f.name.upper(), **kw)


def _fmt(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return " ".join(str(v) for v in value)
    return str(value)


def dataclass_from_args(cls: type, ns: argparse.Namespace):
    """Build ``cls`` from a parsed namespace (tuple fields converted back to tuples)."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if not f.init or not hasattr(ns, f.name):
            continue
        v = getattr(ns, f.name)
        tp, _ = _unwrap_optional(hints[f.name])
        if get_origin(tp) is tuple and isinstance(v, list):
            v = tuple(v)
        values[f.name] = v
    cfg = cls(**values)
    object.__setattr__(cfg, "_given_options", frozenset(values))
    return cfg


def given_options(cfg: Any) -> frozenset[str]:
    """Fields the user set: those given on the command line when ``cfg`` came from
    :func:`dataclass_from_args`, plus every field that differs from its default."""
    given = set(getattr(cfg, "_given_options", ()))
    for f in dataclasses.fields(cfg):
        if f.default is not dataclasses.MISSING and getattr(cfg, f.name) != f.default:
            given.add(f.name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            given.add(f.name)
    return frozenset(given)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config (Paths as strings), for saving run configs."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            v = config_to_dict(v)
        elif isinstance(v, Path):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out
