"""The formats reference, ``docs/formats.md``, generated from the code's own declarations.

The config tables come from :data:`platoon.core.config.SCHEMA`, the wire table
from :data:`platoon.deploy.wire.KEY_EXPRESSIONS` and
:data:`platoon.deploy.wire.JSON_SCHEMAS`. The prose around them is written by
hand; each generated table stands between two markers,
``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``, and is rewritten in
place::

    python -m platoon.deploy.reference docs/formats.md          # rewrite the tables
    python -m platoon.deploy.reference docs/formats.md --check  # exit 1 if they are stale
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable

from platoon.core.config import HOST_KEYS, SCHEMA, TOP_LEVEL
from platoon.deploy.wire import JSON_SCHEMAS, KEY_EXPRESSIONS

__all__ = ["TABLES", "config_table", "fill_tables", "render", "wire_table"]


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def config_table() -> str:
    """One row per config key: section, key, type, default, rule, meaning."""
    rows = ["| section | key | type | default | rule | meaning |", "|---|---|---|---|---|---|"]
    sections = [("(top)", TOP_LEVEL), *((f"[{name}]", keys) for name, keys in SCHEMA.items())]
    for section, keys in [*sections, ("[hosts.<name>]", HOST_KEYS)]:
        for name, key in keys.items():
            shown = "required" if key.required else f"`{json.dumps(key.default)}`"
            kinds = key.kind if isinstance(key.kind, tuple) else (key.kind,)
            kind = " or ".join(k.__name__ for k in kinds)
            rows.append(f"| {section} | `{name}` | {kind} | {shown} | {_cell(key.rule)} | {_cell(key.doc)} |")
    return "\n".join(rows)


def _type(schema: dict) -> str:
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    if "enum" in schema:
        return " or ".join(f"`{json.dumps(value)}`" for value in schema["enum"])
    if schema.get("x-msgpack") == "bin":  # in the JSON export a list, on the wire its bytes
        return "bin: float64 numbers, little-endian"
    if schema.get("x-msgpack") == "bytes":  # in the JSON export hex digits
        return "bin"
    if "prefixItems" in schema:
        return "[" + ", ".join(_type(item) for item in schema["prefixItems"]) + "]"
    if schema.get("type") == "array":
        return f"list of {_type(schema['items'])}"
    return {"integer": "int", "number": "float", "string": "str", "object": "map"}.get(schema["type"], "?")


def _fields(schema: dict) -> str:
    return "<br>".join(
        f"`{name}` ({_type(field)}): {_cell(field.get('description', ''))}"
        for name, field in schema["properties"].items()
    )


def wire_table() -> str:
    """One row per kind of message (a link's two forms each): key, what it is, its fields."""
    rows = ["| key under `platoon/<run>/` | message | fields (msgpack map) |", "|---|---|---|"]
    for kind, expression in KEY_EXPRESSIONS.items():
        schema = JSON_SCHEMAS[kind]
        for form in schema.get("oneOf", [schema]):
            rows.append(f"| `{expression}` | {_cell(form['description'])} | {_fields(form)} |")
    rows.append(
        "| `alive/<role>` | liveliness token of a process (`plant`, `logger`, `vehicle-<i>`,"
        " `sensors-<host>`) | none |"
    )
    rows.append(
        "| `ready/vehicle-<i>` | liveliness token of vehicle i once it has seen every vehicle's"
        " `alive` token; the plant's first step waits for all of them | none |"
    )
    return "\n".join(rows)


#: Name of each generated table -> the function that writes it.
TABLES: dict[str, Callable[[], str]] = {"config": config_table, "wire": wire_table}


def render(text: str) -> str:
    """``text`` with every generated table rewritten from the current declarations."""
    return fill_tables(text, TABLES, every=True)


_MARKED = re.compile(r"(<!-- generated: ([\w-]+) -->\n)(?:.*?\n)?(<!-- end: \2 -->)", re.S)


def fill_tables(text: str, tables: dict[str, Callable[[], str]], every: bool) -> str:
    """``text`` with the part between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``
    written anew by ``tables[NAME]()``, for every such pair it holds.

    Raises
    ------
    ValueError
        A pair names no table, or (``every``) a table has no pair in ``text``.
    """
    found = {match.group(2) for match in _MARKED.finditer(text)}
    if unknown := found - tables.keys():
        raise ValueError(f"no table is called {', '.join(sorted(unknown))}")
    missing = sorted(tables.keys() - found) if every else []
    if missing:
        raise ValueError(f"no <!-- generated: {missing[0]} --> ... <!-- end: {missing[0]} --> markers")
    return _MARKED.sub(lambda match: f"{match.group(1)}{tables[match.group(2)]()}\n{match.group(3)}", text)


if __name__ == "__main__":
    import argparse
    import sys
    from pathlib import Path

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path, help="the formats reference (docs/formats.md)")
    parser.add_argument("--check", action="store_true", help="only check that its tables are current")
    args = parser.parse_args()
    current = args.file.read_text()
    try:
        fresh = render(current)
    except ValueError as error:
        parser.error(f"{args.file}: {error}")
    if args.check:
        sys.exit(0 if fresh == current else 1)
    args.file.write_text(fresh)
