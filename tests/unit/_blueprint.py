"""The views of a rerun blueprint (``bridge.recording.default_blueprint``) and the entities each
one shows, for the blueprint and replay tests."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import rerun.blueprint as rrb


def tab(name: str, blueprint: rrb.Blueprint | None = None) -> Any:
    """The tab (container) of that name."""
    if blueprint is None:
        from bridge.recording import default_blueprint

        blueprint = default_blueprint()
    (found,) = [c for c in blueprint.root_container.contents if c.name == name]
    return found


def views(container: Any) -> Iterator[Any]:
    """Every view under ``container``, depth first."""
    for item in container.contents:
        if hasattr(item, "origin"):
            yield item
        else:
            yield from views(item)


def shows(view: Any, entity: str) -> bool:
    """Whether ``view``'s contents (``$origin/**``, ``path/**`` or exact paths) take
    ``entity``."""
    origin = str(view.origin).strip("/")
    contents = view.contents if isinstance(view.contents, list) else [view.contents]
    target = entity.strip("/")
    for expression in contents:
        text = str(expression).replace("$origin", origin).strip("/")
        if text == "**":
            return True
        if text.endswith("/**"):
            prefix = text[:-3].strip("/")
            if target == prefix or target.startswith(prefix + "/"):
                return True
        elif text == target:
            return True
    return False


def shown(view: Any, entities: Iterable[str]) -> list[str]:
    return sorted(e for e in entities if shows(view, e))
