"""One configuration for every service (ARCHITECTURE.md, principle 4).

Each parameter has a dotted key, a default, a unit, a valid range (or choices)
and a one-line doc.  Parameters are declared next to the code that uses them,
in a ``params.py`` module of each service package (``PARAMS = [Param(...)]``);
:func:`registry` collects them.  The same :meth:`Config.validate_value` checks a
value from a TOML file, from ``--set key=value`` and from the dashboard.
"""
from __future__ import annotations

import importlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping

# Packages searched for a ``params`` module, in the order they print.
PARAM_PACKAGES = (
    "services.common",
    "services.acquisition",
    "services.estimation",
    "services.prediction",
    "services.planning",
    "services.recorder",
    "services.analysis",
    "services.lab",
    "web",
)


class ConfigError(ValueError):
    """A user error in configuration: the message names the key and what is allowed."""


@dataclass(frozen=True)
class Param:
    key: str
    default: Any
    unit: str
    doc: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple | None = None
    tunable: bool = False          # live-tunable from the dashboard
    service: str | None = None     # owning service; defaults from the key's section

    @property
    def kind(self) -> type:
        d = self.default
        if isinstance(d, bool):
            return bool
        if isinstance(d, (list, tuple)):
            return list
        return type(d)

    @property
    def owner(self) -> str:
        return self.service or self.key.split(".", 1)[0]

    def allowed(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind is bool:
            return "true or false"
        if self.lo is not None or self.hi is not None:
            lo = "-inf" if self.lo is None else f"{self.lo:g}"
            hi = "inf" if self.hi is None else f"{self.hi:g}"
            return f"a {self.kind.__name__} in [{lo}, {hi}] {self.unit}".rstrip()
        return f"a {self.kind.__name__}"

    def coerce(self, value: Any) -> Any:
        """Validate and convert one value; raise ConfigError naming key and range."""
        k = self.kind
        bad = ConfigError(f"{self.key}: {value!r} is not allowed; expected {self.allowed()}")
        if isinstance(value, str) and k is not str:
            value = _parse_scalar(value)
        if k is bool:
            if not isinstance(value, bool):
                raise bad
            return value
        if k is list:
            if not isinstance(value, (list, tuple)) or len(value) != len(self.default):
                raise bad
            try:
                out = [float(v) for v in value]
            except (TypeError, ValueError):
                raise bad from None
            if not all(math.isfinite(v) for v in out):
                raise bad
            for v in out:
                self._check_range(v, bad)
            return out
        if k is int:
            if isinstance(value, bool) or not isinstance(value, int):
                if isinstance(value, float) and value.is_integer():
                    value = int(value)
                else:
                    raise bad
        elif k is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise bad
            value = float(value)
            if not math.isfinite(value):
                raise bad
        elif k is str:
            if not isinstance(value, str):
                raise bad
        if self.choices is not None and value not in self.choices:
            raise bad
        if k in (int, float):
            self._check_range(value, bad)
        return value

    def _check_range(self, v: float, bad: ConfigError) -> None:
        if (self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi):
            raise bad


def _parse_scalar(text: str) -> Any:
    """Parse a ``--set`` value as TOML would (numbers, booleans, arrays), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


_REGISTRY: dict[str, Param] | None = None


def registry() -> dict[str, Param]:
    """Every declared parameter, by key."""
    global _REGISTRY
    if _REGISTRY is None:
        reg: dict[str, Param] = {}
        for pkg in PARAM_PACKAGES:
            try:
                mod = importlib.import_module(pkg + ".params")
            except ModuleNotFoundError as e:
                if e.name in (pkg + ".params", pkg):
                    continue
                raise
            for p in mod.PARAMS:
                if p.key in reg:
                    raise RuntimeError(f"parameter {p.key} declared twice")
                p.coerce(p.default)  # a bad default is a programming error
                reg[p.key] = p
        _REGISTRY = reg
    return _REGISTRY


class Config(Mapping[str, Any]):
    """Validated values for every key, in configuration units (degrees, metres, seconds)."""

    def __init__(self, values: Mapping[str, Any] | None = None):
        self._reg = registry()
        self._values = {k: p.default for k, p in self._reg.items()}
        if values:
            self.update(values)

    # Mapping protocol
    def __getitem__(self, key: str) -> Any:
        try:
            return self._values[key]
        except KeyError:
            raise ConfigError(f"unknown configuration key {key!r}") from None

    def __iter__(self):
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def param(self, key: str) -> Param:
        if key not in self._reg:
            raise ConfigError(f"unknown configuration key {key!r}" + _suggest(key, self._reg))
        return self._reg[key]

    def validate_value(self, key: str, value: Any) -> Any:
        return self.param(key).coerce(value)

    def set(self, key: str, value: Any) -> Any:
        v = self.validate_value(key, value)
        self._values[key] = v
        return v

    def update(self, values: Mapping[str, Any]) -> None:
        """Validate every value first, then apply all: a refused update changes nothing."""
        checked = {k: self.validate_value(k, v) for k, v in values.items()}
        self._values.update(checked)

    def section(self, prefix: str) -> dict[str, Any]:
        """Values under ``prefix.`` with the prefix stripped."""
        n = len(prefix) + 1
        return {k[n:]: v for k, v in self._values.items() if k.startswith(prefix + ".")}

    def for_service(self, service: str) -> dict[str, Any]:
        return {k: v for k, v in self._values.items() if self._reg[k].owner == service}

    def copy(self) -> "Config":
        c = Config.__new__(Config)
        c._reg = self._reg
        c._values = dict(self._values)
        return c

    def as_dict(self) -> dict[str, Any]:
        return dict(self._values)

    def to_toml(self, with_docs: bool = True) -> str:
        return to_toml(self._values, self._reg if with_docs else None)

    @classmethod
    def load(cls, config_file: str | Path | None = None, sets: Iterable[str] = ()) -> "Config":
        """Defaults, then a TOML file, then ``key=value`` overrides, all validated."""
        cfg = cls()
        if config_file:
            cfg.update(read_toml(config_file))
        overrides = {}
        for s in sets:
            if "=" not in s:
                raise ConfigError(f"--set {s!r}: expected key=value")
            k, v = s.split("=", 1)
            overrides[k.strip()] = _parse_scalar(v.strip())
        cfg.update(overrides)
        return cfg


def read_toml(path: str | Path) -> dict[str, Any]:
    """Flatten a TOML file into dotted keys; errors name the file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    flat: dict[str, Any] = {}

    def walk(prefix: str, d: Mapping[str, Any]) -> None:
        for k, v in d.items():
            key = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                walk(key, v)
            else:
                flat[key] = v

    walk("", data)
    reg = registry()
    for k in flat:
        if k not in reg:
            raise ConfigError(f"{path}: unknown configuration key {k!r}" + _suggest(k, reg))
    return flat


def to_toml(values: Mapping[str, Any], reg: Mapping[str, Param] | None = None) -> str:
    """Dotted keys → TOML with one table per section; docs as comments when ``reg`` is given.

    Keys and values are written by ``tomli_w`` (strings with newlines, tabs, quotes or any unicode
    come out as valid TOML); only the layout — a table per section, a comment line before each key,
    which tomli_w cannot write — is ours."""
    import tomli_w

    sections: dict[str, list[str]] = {}
    for key in sorted(values, key=lambda k: (k.rsplit(".", 1)[0] if "." in k else "", k)):
        sec, name = key.rsplit(".", 1) if "." in key else ("", key)
        lines = sections.setdefault(sec, [])
        if reg is not None and key in reg:
            p = reg[key]
            doc = f"{p.doc} [{p.unit or '-'}] allowed: {p.allowed()}" + ("  (live-tunable)" if p.tunable else "")
            lines.extend("# " + part for part in doc.splitlines() or [""])
        lines.append(tomli_w.dumps({name: _plain(values[key])}).rstrip("\n"))
    out = []
    for sec, lines in sections.items():
        if sec:
            out.append("[" + ".".join(_toml_key(part) for part in sec.split(".")) + "]")
        out.extend(lines)
        out.append("")
    return "\n".join(out)


def _toml_key(part: str) -> str:
    """One key part as tomli_w writes it (bare, or quoted when it must be)."""
    import tomli_w

    return tomli_w.dumps({part: 0}).split(" = ", 1)[0]


def _plain(v: Any) -> Any:
    # tomli_w writes lists, not tuples
    return [_plain(x) for x in v] if isinstance(v, (list, tuple)) else v


def _suggest(key: str, reg: Mapping[str, Param]) -> str:
    import difflib

    near = difflib.get_close_matches(key, list(reg), n=1)
    return f" (did you mean {near[0]!r}?)" if near else ""
