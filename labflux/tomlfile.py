"""Read a TOML file into a pydantic model, with one clear message per problem for people.

Only a regular file of at most ``MAX_TOML_BYTES`` (1 MB) is read (not ``/dev/zero``, a FIFO,
a folder: ``read_text_file``); a UTF-8 byte-order mark at its start is accepted.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel, ValidationError

from labflux.errors import UserError
from labflux.safefile import FileTooLarge, NotRegularFile, read_regular

M = TypeVar("M", bound=BaseModel)


def _loc_text(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(top level)"


def _strip_union_tags(loc: tuple, model: type[BaseModel]) -> tuple:
    """Drop the discriminator tags pydantic inserts into error locations ('sweep', 0, 'vmax', ...)."""
    tags: frozenset[str] = getattr(model, "loc_tags", frozenset())
    return tuple(p for p in loc if not (isinstance(p, str) and (p in tags or "[" in p or p == "Span")))


def _models_in(annotation) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (through lists, unions, Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    if hasattr(annotation, "__pydantic_fields__") and isinstance(annotation, type):
        return [annotation]
    out = []
    for arg in getattr(annotation, "__args__", ()) or ():
        out.extend(_models_in(arg))
    origin = getattr(annotation, "__origin__", None)
    if origin is not None and not out:
        out.extend(_models_in(origin))
    return out


def _kind_tags(model) -> tuple:
    """The values a model's ``kind: Literal[...]`` field takes (none without such a field)."""
    kind = getattr(model, "__pydantic_fields__", {}).get("kind")
    return getattr(kind.annotation, "__args__", ()) if kind is not None else ()


def _allowed_keys(model, loc: tuple) -> list[str]:
    """Keys allowed in the table that holds the last part of ``loc``."""
    candidates = [model]
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        nxt = []
        for cand in candidates:
            fields = getattr(cand, "__pydantic_fields__", {})
            for name, info in fields.items():
                if part in (name, info.alias):
                    nxt.extend(_models_in(info.annotation))
        if nxt:
            candidates = nxt
        else:  # a union tag: keep the member whose `kind` is this tag
            candidates = [c for c in candidates if part in _kind_tags(c)] or candidates
    keys = []
    for cand in candidates[:1]:
        for name, info in getattr(cand, "__pydantic_fields__", {}).items():
            keys.append(info.alias or name)
    return keys


def _short_repr(value, limit: int = 60) -> str:
    """A value as a message shows it: a 10⁵-character name or a 5000-digit number cut short."""
    try:
        text = repr(value)
    except ValueError:  # an int past Python's digit limit for str()
        return f"an integer of about {value.bit_length() * 0.30103:.0f} digits"
    return text if len(text) <= limit else f"{text[: limit - 15]}... ({len(text)} characters)"


def format_validation_error(path: Path | str, exc: ValidationError, model: type[BaseModel]) -> str:
    """One line a problem: ``path: field: message`` (``path`` may name where the data came from)."""
    lines = []
    errors = exc.errors()
    located: dict[str, list[str]] = {}
    for err in errors:
        located.setdefault(_loc_text(_strip_union_tags(tuple(err["loc"]), model)), []).append(err["type"])
    for err in errors:
        loc = _loc_text(_strip_union_tags(tuple(err["loc"]), model))
        kind = err["type"]
        if kind in ("list_type", "model_type", "dict_type") and (
            len(located[loc]) > 1
            or any(other.startswith(loc + "[") or other.startswith(loc + ".") for other in located)
        ):
            continue  # a union member that did not match; the other member's error says why
        if kind in ("extra_forbidden", "unexpected_keyword_argument"):
            try:
                allowed = _allowed_keys(model, tuple(err["loc"]))
            except Exception:  # the hint is a courtesy; never let it hide the error
                allowed = []
            msg = "unknown key" + (f" (allowed: {', '.join(allowed)})" if allowed else "")
        elif kind == "missing":
            msg = "required key is missing"
        elif kind == "union_tag_invalid":
            ctx = err.get("ctx", {})
            msg = f"kind must be one of {ctx.get('expected_tags', '')} (got {ctx.get('tag', '')!r})"
        else:
            msg = err["msg"]
            if "input" in err and not isinstance(err["input"], (dict, list)):
                msg += f" (got {_short_repr(err['input'])})"
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, ") :]
        lines.append(f"{path}: {loc}: {msg}")
    return "\n".join(lines)


#: the largest protocol, rig or scene file read (bytes): the shipped ones are under 5 kB
MAX_TOML_BYTES = 1_000_000
#: a UTF-8 byte-order mark, as some editors put at the start of a file
_BOM = "\ufeff"


def read_text_file(path: Path, what: str, limit_bytes: int = MAX_TOML_BYTES) -> str:
    """The UTF-8 text of a file a person named (``what`` names its kind in messages): only a
    regular file of at most ``limit_bytes`` (``safefile.read_regular``); a byte-order mark at
    its start is dropped. Anything else: one ``UserError`` line."""
    try:
        raw = read_regular(path, limit_bytes)
    except FileNotFoundError:
        raise UserError(f"{path}: no such {what} (cannot read it)") from None
    except NotRegularFile as exc:
        if exc.kind == "a folder":
            raise UserError(f"{path}: is a folder, not a {what}") from None
        raise UserError(f"{path}: not a {what}: {exc.kind}, not a regular file") from None
    except FileTooLarge as exc:
        raise UserError(
            f"{path}: not a {what}: over {exc.limit_bytes // 1_000_000} MB "
            f"({'at least ' if exc.size_bytes == exc.limit_bytes + 1 else ''}{exc.size_bytes:,} bytes); "
            f"a {what} is a few kB"
        ) from None
    except OSError as exc:
        raise UserError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise UserError(f"{path}: cannot read the {what}: not UTF-8 text (byte {exc.start})") from None
    return text[len(_BOM) :] if text.startswith(_BOM) else text


def read_toml(path: Path, what: str) -> dict:
    text = read_text_file(Path(path), what)
    if "\x00" in text:
        raise UserError(f"{path}: not a {what}: it holds a NUL byte (a binary file?)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise UserError(f"{path}: not a {what}: arrays or tables nested too deep to read") from None
    except ValueError:  # a number past what Python reads (an integer of thousands of digits)
        raise UserError(f"{path}: not a {what}: a number too long to read (thousands of digits)") from None


def validate_model(data: dict, model: type[M], where: Path | str) -> M:
    """``model`` from an already-parsed table (a file's, or one built in code), every problem
    one line naming ``where`` and the field (``format_validation_error``)."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise UserError(format_validation_error(where, exc, model)) from None


def load_model(path: Path, model: type[M], what: str) -> M:
    """``model`` from the TOML file at ``path`` (``what`` names the kind of file in messages)."""
    return validate_model(read_toml(path, what), model, path)
