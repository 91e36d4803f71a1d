"""The shipped Home Assistant package (``deploy/homeassistant``), read as Home Assistant
reads it: its tags (``!secret`` …) kept for inspection instead of resolved."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

HA = Path(__file__).resolve().parents[2] / "deploy" / "homeassistant"


class Tagged:
    """A Home Assistant tag such as ``!secret name``, kept for inspection."""

    def __init__(self, tag: str, value: str) -> None:
        self.tag, self.value = tag, value


class _HaLoader(yaml.SafeLoader):
    pass


for _tag in ("!secret", "!include", "!include_dir_named", "!env_var"):
    _HaLoader.add_constructor(
        _tag, lambda loader, node, t=_tag: Tagged(t, loader.construct_scalar(node))
    )


def ha(name: str) -> Any:
    """The YAML file ``name`` of the package, tags as :class:`Tagged`."""
    return yaml.load((HA / name).read_text(), Loader=_HaLoader)
