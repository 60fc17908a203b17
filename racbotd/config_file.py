"""Loading the one TOML configuration file: parse, validate, report every error at once.

A bad file never starts anything half-way: ``load_config`` either returns a fully validated,
frozen configuration or raises ``ConfigError`` listing each problem with its field path
(``control.motor.max_current_a``) and reason, so the operator can fix them all in one go.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import ValidationError

from racbotd.config import RacbotdConfig


class ConfigError(Exception):
    """The configuration file cannot be used. ``problems`` holds (field path, reason) pairs."""

    def __init__(self, source: str, problems: list[tuple[str, str]]) -> None:
        self.source = source
        self.problems = problems
        lines = [f"{source}: {len(problems)} configuration error(s)"]
        lines += [f"  {path}: {reason}" for path, reason in problems]
        super().__init__("\n".join(lines))


def parse_config(data: dict[str, Any], source: str = "<config>") -> RacbotdConfig:
    """Validate an already-parsed TOML document."""
    try:
        return RacbotdConfig.model_validate(data)
    except ValidationError as exc:
        problems = []
        for error in exc.errors(include_url=False):
            path = ".".join(str(part) for part in error["loc"]) or "(top level)"
            reason = error["msg"]
            if error["type"] not in ("missing", "extra_forbidden"):
                reason += f" (got {error['input']!r})"
            elif error["type"] == "extra_forbidden":
                reason = "unknown key (check its spelling against `racbotd check-config`)"
            problems.append((path, reason))
        raise ConfigError(source, problems) from None


def load_config(path: str | Path | None) -> RacbotdConfig:
    """Read and validate ``path``; ``None`` gives the embedded default configuration."""
    if path is None:
        return RacbotdConfig()
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(source, [("(file)", exc.strerror or str(exc))]) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, [("(syntax)", str(exc))]) from None
    return parse_config(data, source)


def check_files(config: RacbotdConfig, source: str = "<config>") -> None:
    """Check the files a configuration names that the daemon must be able to use before
    anything starts (today the ``[auth]`` key file: present, readable by this user, not open
    to other users, a key); raises ConfigError. Separate from :func:`load_config`, which
    racbotctl also uses only to find the control socket."""
    from protocol import KeyFileError, load_key_file

    if config.auth.key_file:
        try:
            load_key_file(config.auth.key_file)
        except KeyFileError as exc:
            raise ConfigError(source, [("auth.key_file", str(exc))]) from None


def dump_config(config: RacbotdConfig) -> str:
    """The effective configuration as TOML, every field spelled out (a valid config file)."""
    return tomli_w.dumps(config.model_dump(mode="json", exclude_none=True))
