"""Fast strict JSON decoding of a wire model, derived from its pydantic definition.

The mapper validates every observation a fleet sends; with pydantic that alone was ~30 us per
observation on a slow 2-core machine, most of the worker's budget at 10k observations/s. msgspec
(a compiled decoder) checks the same things in less than half that. So that the messages keep
one definition, nothing here is written per message: `FastDecoder(model)` walks the pydantic
model's fields and builds a msgspec ``Struct`` per model, with the same field names, types,
bounds, lengths, patterns, literals, defaults and nesting, unknown fields forbidden, then runs the
model's own ``mode="after"`` validators on the result. The patterns of string fields and dict keys
are checked in Python against a bounded memory of strings that matched (`_Pattern`): a fleet sends
the same few ids and labels all the time, and msgspec's per-string regex was 40 % of its time. A model using anything this cannot mirror
(field validators, custom validators, non-strict config) is refused when the decoder is built.

The decoded value is the ``Struct``, attribute for attribute the model's fields (not a pydantic
instance). Any payload it refuses is decoded again by `decode_json`, so a rejection carries the
same `WireError` (reason, field, message) as everywhere else; and should pydantic accept what this
refused, pydantic's instance is returned. ``tests/services/test_fastdecode.py`` checks, on valid
payloads and hundreds of mutations of them, that both accept the same payloads with equal values.
"""

from __future__ import annotations

import re
import types
from collections.abc import Callable
from typing import Annotated, Any, Literal, Optional, Union, get_args, get_origin

import annotated_types
import msgspec
from pydantic import StringConstraints
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from schemas.base import WireModel, check_payload_size, decode_json

_BOUNDS = {annotated_types.Ge: "ge", annotated_types.Le: "le", annotated_types.Gt: "gt", annotated_types.Lt: "lt",
           annotated_types.MinLen: "min_length", annotated_types.MaxLen: "max_length"}


class UnsupportedModel(TypeError):
    """The model uses a validation feature the fast decoder cannot mirror exactly."""


def _pattern(pattern: str) -> str:
    """pydantic matches patterns with Rust's regex, where ``$`` is the end of the text; Python's
    ``re`` (which msgspec uses) also lets ``$`` match before a final newline, so ``\\Z`` it is."""
    return pattern[:-1] + r"\Z" if pattern.endswith("$") and not pattern.endswith(r"\$") else pattern


def _meta(metadata: list[Any]) -> dict[str, Any]:
    """msgspec ``Meta`` keywords for pydantic/annotated-types constraint objects."""
    out: dict[str, Any] = {}
    for item in metadata:
        if isinstance(item, FieldInfo):
            out.update(_meta(item.metadata))
        elif type(item) in _BOUNDS:
            key = _BOUNDS[type(item)]
            out[key] = getattr(item, key)
        elif isinstance(item, StringConstraints):
            if item.strip_whitespace or item.to_upper or item.to_lower or item.ascii_only or item.strict is False:
                raise UnsupportedModel(f"string transformations in {item}")
            for key in ("min_length", "max_length", "pattern"):
                if getattr(item, key) is not None:
                    out[key] = _pattern(item.pattern) if key == "pattern" else getattr(item, key)
        elif type(item).__name__ == "_PydanticGeneralMetadata" and set(vars(item)) == {"pattern"}:
            out["pattern"] = _pattern(item.pattern)
        else:
            raise UnsupportedModel(f"constraint {item!r}")
    return out


PATTERN_MEMO_SIZE = 4096
"""Distinct strings remembered per pattern as matching; past this the memory starts afresh."""


class _Pattern:
    """A string pattern checked in Python with a memory of the strings that matched. A fleet sends
    the same few robot ids, run ids and labels over and over; msgspec would run the regex on each
    (1.7 us of its 3.9 us per observation), a set lookup is ~50 ns. Bounded, so unique strings sent
    on purpose cannot grow it without limit."""

    def __init__(self, pattern: str) -> None:
        self.regex = re.compile(pattern)
        self.matched: set[str] = set()

    def check(self, name: str, text: str) -> None:
        if text in self.matched:
            return
        if self.regex.search(text) is None:  # msgspec's own test: search, with ^ and \Z anchors
            raise ValueError(f"{name}: {text!r} does not match {self.regex.pattern!r}")
        if len(self.matched) >= PATTERN_MEMO_SIZE:
            self.matched.clear()
        self.matched.add(text)


def _without_pattern(annotation: Any) -> tuple[Any, str | None]:
    """``Annotated[str, ...]`` with a pattern: the msgspec type with its other constraints, and the
    pattern; ``(None, None)`` for anything else (msgspec checks that as it is)."""
    if get_origin(annotation) is Annotated and get_args(annotation)[0] is str:
        meta = _meta(list(get_args(annotation)[1:]))
        pattern = meta.pop("pattern", None)
        if pattern is not None:
            return (Annotated[str, msgspec.Meta(**meta)] if meta else str), pattern
    return None, None


class _Builder:
    """Struct types per model, built once each (nested models are shared)."""

    def __init__(self) -> None:
        self.structs: dict[type[WireModel], type[msgspec.Struct]] = {}
        self.checks: dict[type[msgspec.Struct], tuple[list[Callable], list[str], list]] = {}
        """Per struct: its model's after-validators, the fields that hold structs with checks, and
        the string fields (or dict keys: ``True``) whose patterns are checked in Python."""

    def type_of(self, annotation: Any) -> Any:
        origin, args = get_origin(annotation), get_args(annotation)
        if origin is Annotated:
            inner, *metadata = args
            meta = _meta(list(metadata))
            return Annotated[self.type_of(inner), msgspec.Meta(**meta)] if meta else self.type_of(inner)
        if isinstance(annotation, type) and issubclass(annotation, WireModel):
            return self.struct(annotation)
        if annotation in (int, float, str, bool) or annotation is type(None):
            return annotation
        if origin is Literal:
            return annotation
        if origin in (Union, types.UnionType):
            return Union[tuple(self.type_of(a) for a in args)]
        if origin is tuple:
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple[self.type_of(args[0]), ...]
            return tuple[tuple(self.type_of(a) for a in args)]
        if origin is dict:
            return dict[self.type_of(args[0]), self.type_of(args[1])]
        raise UnsupportedModel(f"type {annotation!r}")

    def struct(self, model: type[WireModel]) -> type[msgspec.Struct]:
        if model in self.structs:
            return self.structs[model]
        config = model.model_config
        if not (config.get("strict") and config.get("extra") == "forbid" and config.get("allow_inf_nan") is False):
            raise UnsupportedModel(f"{model.__name__}: not strict, extra-forbidding and finite-only")
        decorators = model.__pydantic_decorators__
        if decorators.field_validators or decorators.validators or decorators.root_validators:
            raise UnsupportedModel(f"{model.__name__}: field validators")
        after = []
        for decorator in decorators.model_validators.values():
            if decorator.info.mode != "after":
                raise UnsupportedModel(f"{model.__name__}: a {decorator.info.mode!r} model validator")
            after.append(decorator.func)
        fields = []
        patterns: list[tuple[str, bool, _Pattern]] = []
        for name, info in model.model_fields.items():
            if info.alias not in (None, name):
                raise UnsupportedModel(f"{model.__name__}.{name}: an alias")
            meta = _meta(info.metadata)
            key_type, key_pattern = (_without_pattern(get_args(info.annotation)[0])
                                     if get_origin(info.annotation) is dict else (None, None))
            if key_pattern is not None:
                kind = dict[key_type, self.type_of(get_args(info.annotation)[1])]
                patterns.append((name, True, _Pattern(key_pattern)))
            else:
                kind = self.type_of(info.annotation)
            if "pattern" in meta and info.annotation in (str, Optional[str]):
                patterns.append((name, False, _Pattern(meta.pop("pattern"))))
            if meta:
                kind = Annotated[kind, msgspec.Meta(**meta)]
            if info.default is PydanticUndefined:
                if info.default_factory is not None:
                    raise UnsupportedModel(f"{model.__name__}.{name}: a default factory")
                fields.append((name, kind))
            else:
                fields.append((name, kind, info.default))
        # gc=False: a decoded message holds only numbers, strings, tuples, dicts and other such
        # structs, never a cycle, so the cyclic collector need not track (and rescan) it
        struct = msgspec.defstruct(f"Fast{model.__name__}", fields, kw_only=True, frozen=True,
                                   forbid_unknown_fields=True, gc=False)
        self.structs[model] = struct
        nested = [name for name, info in model.model_fields.items()
                  if any(self.checks[self.structs[m]] != ([], [], []) for m in _models_in(info.annotation))]
        self.checks[struct] = (after, nested, patterns)
        return struct

    def check(self, value: Any) -> None:
        """Check the patterns and run the after-validators of every model in a decoded value,
        innermost first."""
        after, nested, patterns = self.checks[type(value)]
        for name, keys, pattern in patterns:
            text = getattr(value, name)
            if keys:
                for key in text:
                    pattern.check(name, key)
            elif text is not None:
                pattern.check(name, text)
        for name in nested:
            inner = getattr(value, name)
            for item in inner if isinstance(inner, tuple) else (inner,):
                if isinstance(item, msgspec.Struct):
                    self.check(item)
        for func in after:
            func(value)


def _models_in(annotation: Any) -> list[type[WireModel]]:
    """The wire models an annotation refers to, at any depth."""
    if isinstance(annotation, type) and issubclass(annotation, WireModel):
        return [annotation]
    return [m for arg in get_args(annotation) for m in _models_in(arg)]


class FastDecoder:
    """Decodes JSON payloads of one wire model: its fields as a frozen ``Struct``, or the
    `WireError` that `decode_json` gives (see the module docstring)."""

    def __init__(self, model: type[WireModel]) -> None:
        self.model = model
        self._builder = _Builder()
        self._decoder = msgspec.json.Decoder(self._builder.struct(model), strict=True)

    def decode_struct(self, payload: bytes) -> msgspec.Struct:
        """msgspec's decoding and the model's after-validators only: raises `msgspec.DecodeError`
        (or its `ValidationError`) or the validators' `ValueError`."""
        value = self._decoder.decode(payload)
        self._builder.check(value)
        return value

    def __call__(self, payload: bytes) -> Any:
        check_payload_size(self.model.__name__, payload)
        try:
            return self.decode_struct(payload)
        except (msgspec.DecodeError, ValueError):
            return decode_json(self.model, payload)
