"""Recipe configuration: YAML profiles with ``key.sub=value`` command-line overrides.

A profile is a YAML file in ``recipes/config/``; ``defaults: <profile>`` at its top
inherits another profile and overrides it. Overrides on the command line use dotted keys
and YAML values (``collector.total_frames=2000 env.pixels=false``); an override of a key
the profile does not define is refused, so a typo cannot silently do nothing.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml


class ConfigError(ValueError):
    """A bad profile or override; the message names the file or key."""


class Config(dict):
    """A nested dict with attribute access (``cfg.collector.total_frames``)."""

    def __getattr__(self, name: str) -> Any:
        try:
            value = self[name]
        except KeyError as err:
            raise AttributeError(f"config has no key '{name}'") from err
        return Config(value) if isinstance(value, dict) and not isinstance(value, Config) else value

    def __setattr__(self, name: str, value: Any) -> None:
        self[name] = value

    def to_dict(self) -> dict:
        """A plain nested ``dict`` copy (for YAML, wandb, checkpoints)."""
        return {
            k: v.to_dict() if isinstance(v, Config) else copy.deepcopy(v) for k, v in self.items()
        }


def _merge(base: dict, update: Mapping) -> dict:
    out = copy.deepcopy(base)
    for k, v in update.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _to_config(d: Any) -> Any:
    if isinstance(d, Mapping):
        return Config({k: _to_config(v) for k, v in d.items()})
    return d


def load_profile(name_or_path: str | os.PathLike, config_dir: str | os.PathLike) -> dict:
    """Read a profile (by name in ``config_dir`` or by path), resolving ``defaults``."""
    path = Path(name_or_path)
    if not path.suffix:
        path = Path(config_dir) / f"{name_or_path}.yaml"
    if not path.is_file():
        known = sorted(p.stem for p in Path(config_dir).glob("*.yaml"))
        raise ConfigError(f"profile '{name_or_path}' not found (known: {', '.join(known)})")
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        line = f":{mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}{line}: YAML syntax error: {err}") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: a profile must be a mapping")
    parent = doc.pop("defaults", None)
    if parent:
        doc = _merge(load_profile(parent, config_dir), doc)
    return doc


def apply_overrides(cfg: dict, overrides: Sequence[str]) -> dict:
    """Apply ``a.b=value`` overrides; unknown keys raise :class:`ConfigError`."""
    cfg = copy.deepcopy(cfg)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key.sub=value")
        key, raw = item.split("=", 1)
        parts = key.split(".")
        node = cfg
        for i, p in enumerate(parts[:-1]):
            if not isinstance(node.get(p), dict):
                raise ConfigError(
                    f"override '{item}': '{'.'.join(parts[: i + 1])}' is not a section"
                )
            node = node[p]
        if parts[-1] not in node:
            raise ConfigError(f"override '{item}': unknown key '{key}'")
        try:
            node[parts[-1]] = yaml.safe_load(raw) if raw != "" else None
        except yaml.YAMLError as err:
            raise ConfigError(f"override '{item}': bad value ({err})") from None
    return cfg


def make_config(
    profile: str | os.PathLike, overrides: Sequence[str] = (), config_dir: str | os.PathLike = ""
) -> Config:
    """Load a profile, apply overrides and return it with attribute access.

    Example:
        >>> cfg = make_config("quick", ["seed=3"], "recipes/config")  # doctest: +SKIP
        >>> cfg.seed  # doctest: +SKIP
        3
    """
    return _to_config(apply_overrides(load_profile(profile, config_dir), overrides))
