"""The one settings mechanism: frozen pydantic models for every group of settings.

The algorithm configs (`backend.learn.configs`), a task's MDP settings
(`backend.sim.tasks.TaskConfig`), the retargeting and PSO settings (`backend.retarget`) and a
studio session's settings derive from `SettingsModel`. A field is declared once: its type,
`Field(default, ge=…, le=…)` for its range, `Literal[…]` for its choices and the docstring
right under it for its description. From that declaration come the validation, `to_dict` /
`from_dict` (the stored form: a plain JSON dict of field values), `replace`,
`parse_overrides` (CLI `--set key=value`), `json_schema()` (what the REST API serves and the
pages build their forms from) and `field_docs()`.

Validation is strict — "5" is not an integer, 1 is not true, NaN is no number — except where
JSON has no other spelling: an integer field takes 3.0 as 3, and a tuple field (lists of
settings are tuples: the models are immutable) takes a list. Every failure is a
`ConfigError` (a ValueError) whose message names the class, the field and the bad value, and
whose `.field` names the field for the API's error locations. Build settings with the
constructor or `from_dict` (pydantic's `model_validate` would wrap that error in its own
ValidationError).

The bottom layer: must not import anything of DexStudio's.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Iterable, Mapping
from functools import cache
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, ValidationError, create_model, model_validator
from pydantic_core import to_jsonable_python


class ConfigError(ValueError):
    """A setting's key or value that is not acceptable.

    The message names the class, the field and the value; `field` names the field alone
    (dotted into nested settings, e.g. "pso.n_particles"; None when no one field is at fault,
    such as an unknown algorithm name)."""

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field

    def __reduce__(self) -> tuple[Any, ...]:  # keep `field` across processes (Ray, pickles)
        return type(self), (self.message, self.field)


class SettingsModel(BaseModel):
    """Base of every settings class: frozen, unknown keys refused, field docs from the
    attribute docstrings, errors as `error_class` (a ConfigError) naming field and value."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False,
                              use_attribute_docstrings=True)

    #: What a bad value raises (a subclass lets a layer keep its own error type).
    error_class: ClassVar[type[ConfigError]] = ConfigError

    def __init__(self, /, **values: Any) -> None:
        try:
            super().__init__(**values)
        except ValidationError as exc:
            raise config_error(type(self), exc) from None

    @model_validator(mode="before")
    @classmethod
    def _json_spellings(cls, values: Any) -> Any:
        """JSON has one number type and no tuples: a whole float given for an integer field is
        that integer, a list given for a tuple field that tuple (a stored config, a REST body);
        anything else must already have its field's type (strict mode)."""
        if not isinstance(values, dict):
            return values
        props = _schema(cls)["properties"]
        return {key: _from_json(props[key], value) if key in props else value
                for key, value in values.items()}

    # ------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Every field as plain JSON values (tuples become lists, nested settings dicts)."""
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> Self:
        """Build from a dict of field values (a stored config, a REST body): missing keys take
        their defaults, unknown keys raise ConfigError naming them."""
        if not isinstance(values, Mapping) or not all(isinstance(k, str) for k in values):
            raise cls.error_class(f"{cls.__name__}: expected a dict of settings, got "
                                  f"{type(values).__name__}")
        return cls(**values)

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed (validated; unknown names rejected)."""
        return type(self)(**{**dict(self), **changes})

    @classmethod
    def parse_overrides(cls, assignments: Iterable[str]) -> dict[str, Any]:
        """`["key=value", ...]` (CLI `--set`) → typed field values, read by each field's JSON
        type: `true|false|yes|no|on|off|1|0`, `none`/`null` where null is allowed, and lists
        as `64,64`, `64x64` or `[64, 64]`. Ranges are checked when the values are applied."""
        props = cls.json_schema()["properties"]
        out: dict[str, Any] = {}
        for item in assignments:
            key, sep, raw = item.partition("=")
            key, raw = key.strip(), raw.strip()
            if not sep:
                raise cls.error_class(f"--set expects key=value, got {item!r}")
            if key not in props:
                raise cls.error_class(f"unknown {cls.__name__} setting {key!r}; known: "
                                      f"{', '.join(sorted(props))}", key)
            try:
                out[key] = _read(props[key], raw)
            except (ValueError, TypeError) as exc:  # json.JSONDecodeError is a ValueError
                raise cls.error_class(f"{cls.__name__}.{key}: cannot read {raw!r} as "
                                      f"{_json_type(props[key])}", key) from exc
        return out

    # ------------------------------------------------------------ schema
    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON schema of the settings: per field its type (`[type, "null"]` where null is
        allowed), default, description, and its minimum/maximum (of the items, for lists) or
        enum; nested settings inline as objects."""
        return copy.deepcopy(_schema(cls))

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """Each field's docstring, on one line."""
        return {name: _one_line(info.description) for name, info in cls.model_fields.items()}


# ============================================================================ schema
def request_model(source: type[SettingsModel], name: str, fields: Iterable[str], *,
                  doc: str, partial: bool = False,
                  examples: list[dict[str, Any]] | None = None) -> type[BaseModel]:
    """A REST request body made of some of `source`'s fields — the same types, ranges,
    defaults and descriptions, declared once on the settings class. `partial` (a PATCH body):
    every field optional with default None, meaning "keep the current value"."""
    definitions: dict[str, Any] = {}
    for field in fields:
        info = source.model_fields[field]
        if partial:
            info = copy.copy(info)
            info.default, info.default_factory = None, None
            definitions[field] = (info.annotation | None, info)
        else:
            definitions[field] = (info.annotation, info)
    config = ConfigDict(extra="forbid", json_schema_extra={"examples": examples or []})
    return create_model(name, __config__=config, __doc__=doc, __module__=source.__module__,
                        **definitions)


def _one_line(text: str | None) -> str:
    return " ".join((text or "").split())


@cache
def _schema(cls: type[SettingsModel]) -> dict[str, Any]:
    raw = cls.model_json_schema()
    defs = raw.get("$defs", {})
    out = _object(cls, raw, defs)
    doc = (cls.__doc__ or "").strip().splitlines()
    return {"title": cls.__name__, "description": doc[0] if doc else "", **out}


def _object(cls: type[SettingsModel], raw: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    props = {}
    for name, prop in raw["properties"].items():
        info = cls.model_fields[name]
        nested = info.annotation if isinstance(info.annotation, type) and issubclass(
            info.annotation, SettingsModel) else None
        prop = _flat(prop, defs, nested)
        if "default" not in prop and info.default_factory is not None:
            # pydantic's schema leaves out defaults made by a factory.
            prop["default"] = to_jsonable_python(info.get_default(call_default_factory=True))
        props[name] = prop
    out: dict[str, Any] = {"type": "object", "properties": props, "additionalProperties": False}
    if raw.get("required"):
        out["required"] = list(raw["required"])
    return out


def _flat(prop: dict[str, Any], defs: dict[str, Any],
          nested: type[SettingsModel] | None = None) -> dict[str, Any]:
    """pydantic's property schema in the flat shape the pages read: no titles, a nested
    settings class (`nested`) inlined, `X | None` as `type: [X, "null"]` beside X's bounds."""
    prop = {k: v for k, v in prop.items() if k != "title"}
    if len(prop.get("allOf", ())) == 1:  # a reference with siblings (older pydantic)
        prop.update(prop.pop("allOf")[0])
    if "$ref" in prop and nested is not None:
        name = prop.pop("$ref").rsplit("/", 1)[-1]
        prop = {**_object(nested, defs[name], defs), **prop}
    options = prop.get("anyOf", ())
    others = [o for o in options if o.get("type") != "null"]
    if len(options) == 2 and len(others) == 1:
        del prop["anyOf"]
        inner = _flat(others[0], defs)
        prop = {**inner, **prop, "type": [inner["type"], "null"]}
    if "items" in prop:
        prop["items"] = _flat(prop["items"], defs)
    if "prefixItems" in prop:
        prop["prefixItems"] = [_flat(p, defs) for p in prop["prefixItems"]]
    if "description" in prop:
        prop["description"] = _one_line(prop["description"])
    return prop


def _from_json(prop: dict[str, Any], value: Any) -> Any:
    kind = _json_type(prop)
    if kind == "integer" and isinstance(value, float) and value.is_integer():
        return int(value)
    if kind == "array" and isinstance(value, list | tuple):
        prefix = prop.get("prefixItems") or []
        return tuple(_from_json(prefix[i] if i < len(prefix) else prop.get("items", {}), item)
                     for i, item in enumerate(value))
    return value


def _json_type(prop: dict[str, Any]) -> str:
    kind = prop.get("type", "value")
    return next((t for t in kind if t != "null"), "value") if isinstance(kind, list) else kind


_BOOLEANS = {"1": True, "true": True, "yes": True, "on": True,
             "0": False, "false": False, "no": False, "off": False}


def _read(prop: dict[str, Any], raw: str) -> Any:
    """A CLI string → the value its field's JSON type says (ValueError if it cannot be)."""
    kind = _json_type(prop)
    if isinstance(prop.get("type"), list) and raw.lower() in ("none", "null", ""):
        return None
    if kind == "array":
        items = json.loads(raw) if raw.startswith("[") else [
            p.strip() for p in raw.replace("x", ",").split(",") if p.strip()]
        item = prop.get("items") or (prop.get("prefixItems") or [{}])[0]
        return tuple(_read(item, v) if isinstance(v, str) else _read(item, json.dumps(v))
                     for v in items)
    if kind == "boolean":
        if raw.lower() not in _BOOLEANS:
            raise ValueError(raw)
        return _BOOLEANS[raw.lower()]
    if kind == "integer":
        return int(raw)
    if kind == "number":
        return float(raw)
    return raw


# ============================================================================ errors
_RANGE_ERRORS = frozenset({"greater_than", "greater_than_equal", "less_than", "less_than_equal"})
_TYPE_ERRORS = {
    "int_type": "must be an integer", "int_parsing": "must be an integer",
    "int_from_float": "must be an integer", "float_type": "must be a number",
    "float_parsing": "must be a number", "finite_number": "must be finite",
    "bool_type": "must be true or false", "bool_parsing": "must be true or false",
    "string_type": "must be a string", "tuple_type": "must be a list",
    "list_type": "must be a list", "dict_type": "must be an object",
    "model_type": "must be an object of settings",
}


def config_error(cls: type[SettingsModel], exc: ValidationError) -> ConfigError:
    """A pydantic ValidationError of `cls` as one `cls.error_class` naming field and value."""
    errors = exc.errors()
    for error in errors:
        # Our own check (a model validator, a nested settings class) raised a ConfigError:
        # pass it on, its field placed under the field it came from.
        inner = (error.get("ctx") or {}).get("error")
        if isinstance(inner, ConfigError):
            path = [p for p in error["loc"] if isinstance(p, str)]
            if inner.field:
                path.append(inner.field)
            return cls.error_class(inner.message, ".".join(path) or None)
    unknown = [str(e["loc"][0]) for e in errors if e["type"] == "extra_forbidden" and e["loc"]]
    if unknown:
        return cls.error_class(f"unknown {cls.__name__} setting(s): {', '.join(map(repr, unknown))}"
                               f"; known: {', '.join(sorted(cls.model_fields))}", unknown[0])
    error = errors[0]
    loc = error["loc"]
    if error["type"] == "missing" and loc and isinstance(loc[-1], int):  # a short fixed tuple
        loc = loc[:-1]
        error = {**error, "loc": loc, "type": "too_short",
                 "ctx": {"min_length": _property_at(_schema(cls), loc).get("minItems")}}
    where = cls.__name__ + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in loc)
    return cls.error_class(f"{where} {_complaint(cls, error)}", str(loc[0]) if loc else None)


def _complaint(cls: type[SettingsModel], error: Any) -> str:
    kind, ctx = error["type"], error.get("ctx") or {}
    if kind == "missing":
        return "is required"
    value = error.get("input")
    got = f", got {value!r}"
    if value is None:
        return "must not be null"
    prop = _property_at(_schema(cls), error["loc"])
    if kind in _RANGE_ERRORS:
        return f"must be {_range_text(prop)}{got}"
    if kind in ("literal_error", "enum"):
        return f"must be one of {', '.join(map(str, prop.get('enum', ())))}{got}"
    if kind == "too_short":
        return f"must have at least {ctx.get('min_length')} item(s){got}"
    if kind == "too_long":
        return f"must have at most {ctx.get('max_length')} item(s){got}"
    if kind == "string_too_short":
        return f"must be at least {ctx.get('min_length')} character(s) long{got}"
    if kind == "string_too_long":
        return f"must be at most {ctx.get('max_length')} characters long{got}"
    return f"{_TYPE_ERRORS.get(kind, 'is not acceptable (' + error['msg'] + ')')}{got}"


def _property_at(schema: dict[str, Any], loc: tuple[Any, ...]) -> dict[str, Any]:
    """The schema of the field (or list item) an error's location points at."""
    prop: dict[str, Any] = schema
    for part in loc:
        if isinstance(part, int):
            prefix = prop.get("prefixItems") or []
            prop = prefix[part] if part < len(prefix) else prop.get("items", {})
        else:
            prop = prop.get("properties", {}).get(part, {})
    return prop


def _range_text(prop: dict[str, Any]) -> str:
    low = prop.get("minimum", prop.get("exclusiveMinimum"))
    high = prop.get("maximum", prop.get("exclusiveMaximum"))
    open_low, open_high = "exclusiveMinimum" in prop, "exclusiveMaximum" in prop
    if low is not None and high is not None:
        return f"in {'(' if open_low else '['}{low}, {high}{')' if open_high else ']'}"
    if low is not None:
        return f"{'>' if open_low else '≥'} {low}"
    return f"{'<' if open_high else '≤'} {high}"
