"""Writing fitted values into TOML configurations (Python's stdlib reads TOML, not writes).

Both functions use :mod:`tomlkit`, which edits TOML documents with their comments, order
and layout intact, for the whole TOML syntax (dotted keys, inline tables, multi-line
arrays, quoted keys).

:func:`rewrite_values` sets fitted numbers in a copy of the original file text; each
rewritten value gets a provenance comment, and the comment it had before is kept after it
("; before: ...").  A key that is absent (its default was used) is added to its table (the
table is created if needed).  The result is parsed back with :mod:`tomllib` and checked to
hold the new values.

:func:`dump_toml` writes a whole configuration dict (for configs built in code, without a
file).
"""

from __future__ import annotations

import math
import tomllib

import tomlkit
from tomlkit.exceptions import TOMLKitError
from tomlkit.items import Array, InlineTable, Item

from gtmms_casadi.errors import InputError

_COMMENT_GAP = "   "


def _number_item(value: float, comment: str) -> Item:
    if not math.isfinite(value):
        raise InputError(f"cannot write {value} to a configuration")
    item = tomlkit.item(float(value))
    if comment:
        item.comment(comment)
        item.trivia.comment_ws = _COMMENT_GAP
    return item


def _old_comment(item) -> str:
    text = getattr(getattr(item, "trivia", None), "comment", "") or ""
    return text.lstrip("#").strip()


def _parent(doc, parts: list[str], path: str, create: bool):
    """The table holding ``parts[-1]``; missing tables created when ``create``."""
    node = doc
    for depth, part in enumerate(parts[:-1]):
        if part not in node:
            if not create:
                return None
            node[part] = tomlkit.table()
        node = node[part]
        if not hasattr(node, "keys"):
            raise InputError(f"{'.'.join(parts[:depth + 1])}: the configuration holds a "
                             f"value there, so {path} cannot be written")
    return node


def rewrite_values(text: str, values: dict[str, tuple[float, str]]) -> str:
    """``text`` with each key path set to its value, comment ``# <provenance>`` appended.

    ``values``: {key path: (value, provenance text)}.  A value inside an inline table
    (``blend = { a = 0.8, b = 0.2 }``) gets the comment on the table's line; an entry of a
    list of numbers by its index (``flowsheet.units.ball_mill.rd_per_h.1``) the comment on
    the list's line (the provenances of several entries of one list joined by "; ").
    """
    try:
        doc = tomlkit.parse(text)
    except TOMLKitError as exc:
        raise InputError(f"the configuration text is not valid TOML: {exc}") from None
    array_notes: dict[int, tuple] = {}
    for path, (new, prov) in values.items():
        parts = path.split(".")
        if parts[-1].isdigit() and _array_at(doc, parts[:-1]) is not None:
            _set_array_entry(_array_at(doc, parts[:-1]), path, int(parts[-1]), new, prov,
                             array_notes)
            continue
        key = parts[-1]
        parent = _parent(doc, parts, path, create=True)
        if key in parent:
            old = parent[key]
            if isinstance(old, bool) or not isinstance(old, (int, float)):
                raise InputError(f"{path}: the configuration holds {old!r}, not a number")
            if isinstance(parent, InlineTable):
                parent[key] = float(new)
                before = _old_comment(parent)
                parent.comment(prov + (f"; before: {before}" if before and
                                       not before.startswith(prov) else ""))
                parent.trivia.comment_ws = _COMMENT_GAP
            else:
                before = _old_comment(old)
                parent[key] = _number_item(new, prov + (f"; before: {before}" if before else ""))
        else:
            parent[key] = _number_item(new, f"{prov} (the key was absent: default)")
    result = tomlkit.dumps(doc)
    _verify(result, values)
    return result


def _array_at(doc, parts: list[str]):
    """The list of numbers at key path ``parts`` (None if there is none)."""
    node = doc
    for part in parts:
        if not hasattr(node, "keys") or part not in node:
            return None
        node = node[part]
    return node if isinstance(node, Array) else None


def _set_array_entry(array, path: str, index: int, new: float, prov: str, notes: dict):
    """Entry ``index`` of ``array`` set to ``new``; the provenance on the list's line."""
    if index >= len(array):
        raise InputError(f"{path}: the configuration's list has {len(array)} entries")
    old = array[index]
    if isinstance(old, bool) or not isinstance(old, (int, float)):
        raise InputError(f"{path}: the configuration holds {old!r}, not a number")
    if not math.isfinite(new):
        raise InputError(f"cannot write {new} to a configuration")
    array[index] = float(new)
    entry = f"[{index}] {prov}"
    if id(array) not in notes:
        notes[id(array)] = (array, [entry], _old_comment(array))
    else:
        notes[id(array)][1].append(entry)
    _, entries, before = notes[id(array)]
    array.comment("; ".join(entries) + (f"; before: {before}" if before else ""))
    array.trivia.comment_ws = _COMMENT_GAP


def set_strings(text: str, values: dict[str, tuple[str, str]]) -> str:
    """``text`` with each key path set to a string (``flowsheet.units.<unit>.config``, a mill
    file's path) and the comment ``# <note>`` appended; the key must hold a string."""
    doc = tomlkit.parse(text)
    for path, (new, note) in values.items():
        parts = path.split(".")
        parent = _parent(doc, parts, path, create=False)
        if parent is None or not isinstance(parent.get(parts[-1]), str):
            raise InputError(f"{path}: the configuration holds no text there")
        before = _old_comment(parent[parts[-1]])
        item = tomlkit.item(str(new))
        item.comment(note + (f"; before: {before}" if before else ""))
        item.trivia.comment_ws = _COMMENT_GAP
        parent[parts[-1]] = item
    return tomlkit.dumps(doc)


def _verify(text: str, values: dict[str, tuple[float, str]]):
    data = tomllib.loads(text)
    for path, (new, _) in values.items():
        node = data
        for part in path.split("."):
            node = node[int(part)] if isinstance(node, list) else node[part]
        if float(node) != float(new):
            raise AssertionError(f"TOML rewrite of {path} failed: {node} != {new}")


def _plain(value):
    """numpy scalars and arrays as Python numbers and lists (tomlkit writes those)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _plain(value.tolist())
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"cannot write {value} to a configuration")
    return value


def dump_toml(data: dict, comments: dict[str, str] | None = None) -> str:
    """A nested dict as TOML text; ``comments`` {key path: text} adds ``# text`` to lines."""
    doc = tomlkit.document()
    for k, v in _plain(data).items():
        doc[k] = v
    for path, text in (comments or {}).items():
        parts = path.split(".")
        parent = _parent(doc, parts, path, create=False)
        if parent is not None and parts[-1] in parent and isinstance(parent[parts[-1]], Item):
            parent[parts[-1]].comment(text)
    out = tomlkit.dumps(doc)
    tomllib.loads(out)
    return out


# ----------------------------------------------------------------------------- circuits

#: The bundled DEM table's name (``energy.dem_table``): not a path.
BUNDLED_DEM_TABLES = ("lkab_ka2",)


def fitted_texts(config, values: dict[str, tuple[float, str]], target) -> dict:
    """{path: text} of a fitted configuration to be written at ``target``.

    ``values``: {parameter name: (value, provenance)}.  A parameter of one of a circuit's
    other mills (``flowsheet.units.<unit>.<key path in its definition>``, docs/circuits.md)
    is written into that mill's definition: the inline table
    ``[flowsheet.units.<unit>.config]`` of the circuit file, or - for a mill in its own file
    (``config = "mill.toml"``) - a new file ``<target stem>.<unit>.toml`` beside ``target``,
    a copy of the mill file with the values rewritten (the input mill file is never
    rewritten), which the fitted circuit then names.  The other values go to their key path
    in the circuit file (a perfect-mixing ball mill's ``rd_per_h.1``: an entry of its
    list).  Relative paths (mill files, ``energy.dem_table`` CSVs) are re-expressed from
    the target's folder, so the fitted files read the same files as the inputs.
    """
    from pathlib import Path

    target = Path(target)
    source = Path(config.source)
    own, units = _split_by_file(config.raw, values, source.parent)
    texts = {}
    renamed = {}
    for unit, (mill_file, unit_values) in units.items():
        path = target.with_name(f"{target.stem}.{unit}.toml")
        text = rewrite_values(mill_file.read_text(encoding="utf-8"), unit_values)
        texts[path] = relocate_paths(text, mill_file.parent, target.parent)
        renamed[f"flowsheet.units.{unit}.config"] = (
            path.name, f"the fitted copy of {mill_file.name} (written with this file)")
    text = rewrite_values(source.read_text(encoding="utf-8"), own)
    text = relocate_paths(text, source.parent, target.parent, skip=set(renamed))
    if renamed:
        text = set_strings(text, renamed)
    return {target: text, **texts}


def _split_by_file(raw: dict, values: dict, source_dir) -> tuple[dict, dict]:
    """(values of the circuit file by their raw key path, {unit: (its mill file, values by
    key path in that file)}); ``source_dir``: the circuit file's folder (mill files relative
    to it)."""
    from pathlib import Path

    own, units = {}, {}
    for name, item in values.items():
        parts = name.split(".")
        unit = raw.get("flowsheet", {}).get("units", {}).get(parts[2]) \
            if len(parts) > 3 and parts[:2] == ["flowsheet", "units"] else None
        if not isinstance(unit, dict) or "config" not in unit or parts[3] == "config":
            own[name] = item
        elif isinstance(unit["config"], dict):
            own[".".join(parts[:3] + ["config"] + parts[3:])] = item
        else:
            path = Path(unit["config"])
            if not path.is_absolute():
                path = Path(source_dir) / path
            units.setdefault(parts[2], (path, {}))[1][".".join(parts[3:])] = item
    return own, units


def relocate_paths(text: str, source_dir, target_dir, skip=()) -> str:
    """``text`` (a mill or circuit config read from ``source_dir``) with its relative paths
    (``energy.dem_table`` CSVs, ``flowsheet.units.<unit>.config`` mill files) rewritten to
    be read from ``target_dir`` (unchanged when the two folders are one)."""
    import os
    from pathlib import Path

    source_dir, target_dir = Path(source_dir).resolve(), Path(target_dir).resolve()
    if source_dir == target_dir:
        return text
    doc = tomlkit.parse(text)
    keys = [["energy", "dem_table"]]
    keys += [["flowsheet", "units", u, "config"]
             for u in doc.get("flowsheet", {}).get("units", {})]
    for parts in keys:
        if ".".join(parts) in skip:
            continue
        parent = _parent(doc, parts, ".".join(parts), create=False)
        old = parent.get(parts[-1]) if parent is not None else None
        if not isinstance(old, str) or old in BUNDLED_DEM_TABLES or Path(old).is_absolute():
            continue
        item = tomlkit.item(os.path.relpath(source_dir / old, target_dir))
        item.trivia.comment = old.trivia.comment if hasattr(old, "trivia") else ""
        item.trivia.comment_ws = getattr(getattr(old, "trivia", None), "comment_ws", "")
        parent[parts[-1]] = item
    return tomlkit.dumps(doc)
