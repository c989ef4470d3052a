"""``python jobs/<job>.py --help [SECTION]``: every key of a job's schema, read from the schema itself.

The text of each key is the comment written above (or beside) its field in the schema's source,
the same comment a reader of the code sees, so the help can never drift from the code. A field's
``description`` wins where one is set. Defaults are the job's own (its ``conf/<job>.yaml`` over the
schema), so ``--help`` shows what a bare run would use. Sections follow the nesting of the schema:
``loop``, ``loop.verify``, ``models.N`` (every item of a list), ``sources.<name>`` (every value of
a mapping), one section per variant of a union.
"""

from __future__ import annotations

import ast
import inspect
import io
import textwrap
import tokenize
import types
import typing
from dataclasses import dataclass, field
from functools import cache
from typing import Any, Literal, Union

from pydantic import BaseModel

from selfrevision.errors import ConfigError

TOP = "top level"


@dataclass
class Section:
    name: str
    doc: str
    keys: list[tuple[str, str, str, str]] = field(default_factory=list)  # key, type, default, comment


@cache
def field_comments(cls: type) -> dict[str, str]:
    """The comment block above each annotated field of ``cls`` (and any comment on its lines)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
    lines = source.splitlines()
    found: dict[str, str] = {}
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above, line = [], node.lineno - 1
        while line >= 1 and line in comments and lines[line - 1].lstrip().startswith("#"):
            above.insert(0, comments[line])
            line -= 1
        beside = [comments[n] for n in range(node.lineno, (node.end_lineno or node.lineno) + 1) if n in comments]
        found[node.target.id] = " ".join(above + beside)
    return found


def _comment(cls: type[BaseModel], name: str) -> str:
    info = cls.model_fields[name]
    if info.description:
        return info.description
    for klass in cls.__mro__:  # the class that declares the field holds its comment
        if name in getattr(klass, "__annotations__", {}):
            return field_comments(klass).get(name, "")
    return ""


def type_name(annotation: Any) -> str:
    """A short, readable form of a field's type: ``int | null``, ``crv|p0|...``, ``list[str]``."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is type(None):
        return "null"
    if origin is Literal:
        return "|".join(str(a) for a in args)
    if origin in (Union, types.UnionType):
        return " | ".join(type_name(a) for a in args)
    if origin is typing.Annotated:
        return type_name(args[0])
    if origin in (list, dict, tuple, set):
        return f"{origin.__name__}[{', '.join(type_name(a) for a in args)}]"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "section"
    return getattr(annotation, "__name__", str(annotation))


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    """The config sections a field holds, through ``X | None``, ``Annotated`` and unions."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def _container(annotation: Any) -> tuple[str, Any] | None:
    """``("N", item)`` for a list of sections, ``("<name>", value)`` for a mapping of them."""
    for candidate in [annotation, *typing.get_args(annotation)]:
        origin, args = typing.get_origin(candidate), typing.get_args(candidate)
        if origin is list and args and _models_in(args[0]):
            return "N", args[0]
        if origin is dict and len(args) == 2 and _models_in(args[1]):
            return "<name>", args[1]
    return None


def _show(value: Any) -> str:
    if isinstance(value, BaseModel):
        return "(section)"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return repr(value) if value == "" or value.strip() != value else value
    if isinstance(value, list | dict) and any(isinstance(v, BaseModel) for v in
                                              (value.values() if isinstance(value, dict) else value)):
        return f"({len(value)} configured)"
    return str(value)


def _default(cls: type[BaseModel], name: str, value: Any, has_value: bool) -> str:
    if has_value:
        return _show(value)
    info = cls.model_fields[name]
    if info.default_factory is not None:
        try:
            return _show(info.default_factory())
        except Exception:  # a factory that needs context (a timestamp, a nested model)
            return "(computed)"
    return "(required)" if info.is_required() else _show(info.default)


def sections(schema: type[BaseModel], resolved: BaseModel | None = None) -> list[Section]:
    """Every section of ``schema``, in declaration order, with the keys it holds."""
    out: list[Section] = []

    def walk(cls: type[BaseModel], prefix: str, value: BaseModel | None) -> None:
        own_doc = inspect.cleandoc(cls.__dict__.get("__doc__") or "")  # not a base class's docstring
        section = Section(prefix or TOP, own_doc.split("\n\n")[0].replace("\n", " "))
        out.append(section)
        nested: list[tuple[str, type[BaseModel], BaseModel | None]] = []
        for name, info in cls.model_fields.items():
            key = f"{prefix}.{name}" if prefix else name
            current = getattr(value, name, None) if value is not None else None
            section.keys.append((key, type_name(info.annotation),
                                 _default(cls, name, current, value is not None), _comment(cls, name)))
            container = _container(info.annotation)
            if container:
                label, item = container
                items = (current if isinstance(current, list) else list((current or {}).values()))
                first = items[0] if items and isinstance(items[0], BaseModel) else None
                for model in _models_in(item):
                    suffix = _variant(model, len(_models_in(item)))
                    nested.append((f"{key}.{label}{suffix}", model, first if isinstance(first, model) else None))
                continue
            for model in _models_in(info.annotation):
                nested.append((key, model, current if isinstance(current, model) else None))
        for key, model, current in nested:
            walk(model, key, current)

    walk(schema, "", resolved)
    return out


def _variant(model: type[BaseModel], n_variants: int) -> str:
    if n_variants < 2:
        return ""
    kind = model.model_fields.get("kind")
    return f" (kind={kind.default})" if kind is not None else f" ({model.__name__})"


def render_help(job: str, schema: type[BaseModel], resolved: BaseModel | None, section: str | None = None) -> str:
    """The help text of ``job``; ``section`` limits it to one section and its subsections."""
    found = sections(schema, resolved)
    if section:
        chosen = [s for s in found if s.name == section or s.name.startswith(section + ".")
                  or s.name.split(" (")[0] == section]
        if not chosen:
            names = sorted({s.name.split(" (")[0] for s in found if s.name != TOP})
            raise ConfigError(f"--help: no section {section!r} in the {job} job; sections: {', '.join(names)}")
        found = chosen
    lines = [f"python jobs/{job}.py [config=FILE] [key=value ...]   (--help SECTION for one section; "
             "print_config=true prints the resolved config)", ""]
    for s in found:
        lines.append(f"[{s.name}]" + (f"  {s.doc}" if s.doc else ""))
        width = max((len(k) for k, *_ in s.keys), default=0)
        for key, kind, default, comment in s.keys:
            lines.append(f"  {key:<{width}}  " + (f"[{key}] below" if kind == "section" else f"{kind} = {default}"))
            if comment:
                lines.extend(textwrap.wrap(comment, 100, initial_indent=" " * 6, subsequent_indent=" " * 6))
        lines.append("")
    return "\n".join(lines)
