"""Typed configs: frozen dataclasses read from TOML, with ``--set key.sub=value`` overrides.

The field docstrings (a string literal right after a field, as in cleanrl's ``Args``) are
the documentation and the command-line help. Loading is strict: an unknown key, a wrong
type or a failed ``validate()`` names the file and the dotted key.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import inspect
import itertools
import json
import textwrap
import tomllib
import types
import typing
import warnings
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from rgdagger.errors import ConfigError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Field name -> docstring written under the field in the class body."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0]
    docs: dict[str, str] = {}
    stmts = getattr(body, "body", [])
    for prev, stmt in itertools.pairwise(stmts):
        if (
            isinstance(prev, ast.AnnAssign)
            and isinstance(prev.target, ast.Name)
            and isinstance(stmt, ast.Expr)
            and isinstance(stmt.value, ast.Constant)
            and isinstance(stmt.value.value, str)
        ):
            docs[prev.target.id] = " ".join(stmt.value.value.split())
    return docs


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check/convert one TOML value against a field's annotation."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} does not match {_type_name(tp)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if origin is tuple and args:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
            return tuple(
                _coerce(v, a, f"{where}[{i}]")
                for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        vt = args[1] if args else Any
        return {str(k): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise ConfigError(f"{where}: expected a path string, got {value!r}")
        return Path(value)
    if isinstance(value, tp):
        return value
    raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")


def from_dict(cls: type[T], data: Mapping[str, Any], where: str = "config") -> T:
    """Build a config dataclass from a mapping; strict about keys and types."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where or 'config'}: unknown key {', '.join(unknown)}"
            f"{_did_you_mean(unknown[0], fields)} (known: {', '.join(sorted(fields))})"
        )
    kwargs = {
        name: _coerce(value, hints[name], f"{where}.{name}" if where else name)
        for name, value in data.items()
    }
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or 'config'}: {exc}") from exc
    return obj


def to_dict(obj: Any) -> Any:
    """A config as plain TOML/JSON-able data (paths as strings, tuples as lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _set_dotted(tree: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {dotted}: {key} is not a table")
        node = child
    node[keys[-1]] = value


def _did_you_mean(key: str, known: Collection[str]) -> str:
    """``"; did you mean X?"`` for the nearest of ``known`` (difflib), or nothing."""
    close = difflib.get_close_matches(key, sorted(known), n=1, cutoff=0.6)
    return f"; did you mean {close[0]}?" if close else ""


def leaf_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key a config class takes (``sim.speed_kmh``, ...), tables descended."""
    return [key for key, _, _ in describe(cls, prefix)]


def check_override_key(cls: type, key: str, text: str, prefix: str = "") -> None:
    """Refuse a ``--set`` key ``cls`` does not have, naming the ``--set`` argument (not a
    config file) and the nearest known key (``prefix`` + key, where ``cls`` is one table of
    a larger config); a key under a free-form table (a ``dict`` field such as
    ``select.ranges``) is the field's to check."""
    node: Any = cls
    parts = key.split(".")
    for depth, part in enumerate(parts):
        if not (isinstance(node, type) and dataclasses.is_dataclass(node)):
            return  # below a dict/Any field: its own validation answers
        fields = {f.name: f for f in dataclasses.fields(node) if f.init}
        if part not in fields:
            near = _did_you_mean(prefix + key, leaf_keys(cls, prefix))
            if not near:  # e.g. a key of a table that has no leaves by that name
                near = _did_you_mean(part, fields)
                where = prefix + ".".join(parts[:depth])
                if near and where:
                    near = near.replace("mean ", f"mean {where.rstrip('.')}.")
            raise ConfigError(f"--set {text}: unknown key {prefix + key!r}{near}")
        node = typing.get_type_hints(node)[part]
        if depth < len(parts) - 1 and not (
            isinstance(node, type) and dataclasses.is_dataclass(node)
        ):
            origin = typing.get_origin(node)
            if node is Any or origin is dict or node is dict:
                return
            raise ConfigError(
                f"--set {text}: {'.'.join(parts[: depth + 1])} is a value, not a table"
            )


def parse_override(text: str) -> tuple[str, Any]:
    """``key.sub=value`` -> (dotted key, TOML value); bare words are read as strings."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set {text!r}: bad key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file with an error that names the file and the line."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None


def merge(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: tables merge, everything else is replaced."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


ConfigPaths = str | Path | Sequence[str | Path] | None
"""One config file, several (merged in order, the later over the earlier: ``--config`` given
more than once), or none."""


def config_paths(path: ConfigPaths) -> list[Path]:
    """``path`` as a list of files (empty: the built-in defaults alone)."""
    if path is None:
        return []
    if isinstance(path, (str, Path)):
        return [Path(path)]
    return [Path(p) for p in path]


def load(cls: type[T], path: ConfigPaths = None, overrides: Sequence[str] = ()) -> T:
    """Defaults, then the TOML file(s) in order, then ``--set`` overrides, checked against
    ``cls``."""
    paths = config_paths(path)
    data: dict[str, Any] = to_dict(cls())
    for p in paths:
        data = merge(data, read_toml(p))
    for text in overrides:
        key, value = parse_override(text)
        check_override_key(cls, key, text)  # a bad key is the --set argument's, not a file's
        _set_dotted(data, key, value)
    try:
        return from_dict(cls, data, where="")
    except ConfigError as exc:
        where = " + ".join(map(str, paths)) if paths else "config"
        raise ConfigError(f"{where}: {exc}") from None


def replace(obj: T, **changes: Any) -> T:
    """dataclasses.replace, re-running validation; errors become ConfigError."""
    try:
        return dataclasses.replace(obj, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from exc


def describe(cls: type, prefix: str = "") -> list[tuple[str, str, str]]:
    """(dotted key, default, docstring) for every leaf field: the reference in the README."""
    rows: list[tuple[str, str, str]] = []
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    default = cls()
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        tp = hints[f.name]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            rows.extend(describe(tp, key + "."))
        else:
            rows.append((key, repr(to_dict(getattr(default, f.name))), docs.get(f.name, "")))
    return rows


# --- the same run's config? ------------------------------------------------------------------
STAGE_KEYS = (
    "train.members",
    "train.safety_head",
    "train.warm_start",
    "train.device",
    "train.threads",
    "train.progress",
    "experiment.runs_dir",
)
"""Keys that differ between the stages of one run by design: a stage's own flags set them
(``rgdagger-train --members 3 --safety-head --warm-start``) or they change how, not what, a
stage computes. A config-differs warning never names them."""


@dataclasses.dataclass(frozen=True)
class Difference:
    """One dotted key whose value differs: ours (this stage's) and the recorded one."""

    key: str
    ours: Any
    recorded: Any

    def __str__(self) -> str:
        return f"{self.key} {_short(self.ours)} here, {_short(self.recorded)} recorded"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _leaves(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out |= _leaves(value, dotted + ".")
        else:
            out[dotted] = value
    return out


def _ignored(key: str, ignore: Collection[str]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in ignore)


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b  # true is not 1
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)  # 300 and 300.0 (a TOML integer for a float key)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def config_differences(
    ours: Mapping[str, Any], recorded: Mapping[str, Any], *, ignore: Collection[str] = ()
) -> list[Difference]:
    """The dotted keys whose values differ between two resolved configs (plain data, as
    ``to_dict`` and the log metadata / checkpoint card hold them), in ``ours``' order (the
    config's sections in their order: seed, sim, tracks, ...). Only keys both have are
    compared: a config another version of the toolkit recorded lacks the keys added since
    (and has those removed), which is no difference in the run. ``ignore``
    holds dotted keys or prefixes (``"rules"`` leaves out the whole table). Pure: no I/O."""
    a, b = _leaves(ours), _leaves(recorded)
    return [
        Difference(key, a[key], b[key])
        for key in a
        if key in b and not _ignored(key, ignore) and not _same(a[key], b[key])
    ]


def describe_differences(diffs: Sequence[Difference], limit: int = 4) -> str:
    """The first ``limit`` differences in one line, then how many more keys differ."""
    text = "; ".join(map(str, diffs[:limit]))
    more = len(diffs) - limit
    return text + (f" (and {more} more key{'s' if more != 1 else ''})" if more > 0 else "")


class ConfigWarning(UserWarning):
    """A stage runs with another config than the one its inputs were made with."""


def warn_config_differs(
    ours: Mapping[str, Any], recorded: Mapping[str, Mapping[str, Any] | None],
    *, ignore: Collection[str] = (),
) -> dict[str, list[Difference]]:  # fmt: skip
    """Warn when ``ours`` (this stage's resolved config) differs from the configs recorded in
    its inputs (``recorded``: a name such as a log's path or "the card of X.safetensors" ->
    its config), outside ``STAGE_KEYS`` and ``ignore``: one ``ConfigWarning`` line per
    distinct set of differences, naming how many inputs share it. An input that records no
    config (an older file) is skipped. Returns the differences by input."""
    found: dict[str, list[Difference]] = {}
    groups: dict[str, list[str]] = {}
    for name, config in recorded.items():
        if not config:
            continue
        diffs = config_differences(ours, config, ignore=(*STAGE_KEYS, *ignore))
        if diffs:
            found[name] = diffs
            groups.setdefault(describe_differences(diffs), []).append(name)
    for text, names in groups.items():
        what = " and ".join(names) if len(names) <= 2 else f"{len(names)} inputs ({names[0]}, ...)"
        warnings.warn(
            f"the config differs from the one recorded in {what}: {text}; "
            "pass the run's --config (and --set) to every stage",
            ConfigWarning,
            stacklevel=2,
        )
    return found


def card_config(checkpoint: str | Path) -> dict | None:
    """The config recorded in a checkpoint's card (``X.json`` beside ``X.safetensors``), or
    None when there is no readable card (the loader reports that, with what it looked for)."""
    card = Path(checkpoint).with_suffix(".json")
    try:
        config = json.loads(card.read_text(encoding="utf-8")).get("config")
    except (OSError, ValueError, AttributeError):
        return None
    return config if isinstance(config, dict) else None


NOVICE_VARYING = ("rules",)
"""What a drive may change against its novice's card: the rule's thresholds (a calibrated
budget variant's ``[rules]`` fragment); the novice does not depend on them."""


def warn_novice_config(config: dict, novice: Path | None) -> None:
    """Warn when a drive's resolved ``config`` differs from the one its novice was trained
    with (its card), outside ``configlib.STAGE_KEYS`` and ``NOVICE_VARYING``."""
    if novice is not None:
        warn_config_differs(
            config, {f"the card of {novice}": card_config(novice)}, ignore=NOVICE_VARYING
        )
