"""The one rule for scene ids and labels, and the one check that rows name scenes their dataset holds.

A scene id or a label becomes a file name (KITTI's label_2/<id>.txt, a label file read back by id), a
word of a KITTI label line and of scene_ids.txt or a split file. One rule keeps every such name one
harmless word: letters, digits and _ - . # (composed scenes are "<id>#k"), at most NAME_MAX_LENGTH
characters, starting with a letter, digit or _ (not a hidden file, an option or a comment), no '..':
no whitespace or newline (an injected line, a split word), no path separator (a file elsewhere).
Ingest applies it to what it stores, every reader to the scene_id and label columns (TableRules.names).
"""

from __future__ import annotations

import re

import pyarrow.compute as pc

from ss3dctl.errors import InputError, one_line

NAME_MAX_LENGTH = 128
NAME_RULE = f"letters, digits and _ - . # only, at most {NAME_MAX_LENGTH}, starting with a letter, digit or _, no '..'"
_NAME_PATTERN = rf"[A-Za-z0-9_][A-Za-z0-9_.#-]{{0,{NAME_MAX_LENGTH - 1}}}"  # Python's re and Arrow's RE2 read it alike
_NAME = re.compile(_NAME_PATTERN)


def name_problem(name) -> str | None:
    """Why ``name`` is not a valid scene id or label (:data:`NAME_RULE`), else None."""
    if not isinstance(name, str):
        return "is not text"
    if len(name) > NAME_MAX_LENGTH:
        return f"is longer than {NAME_MAX_LENGTH} characters"
    if not _NAME.fullmatch(name) or ".." in name:
        return f"is not a valid name ({NAME_RULE})"
    return None


def check_name(name, what: str, where, error: type[InputError] = InputError) -> str:
    """``name`` if it is a valid scene id or label, else one ``error`` line: ``WHERE: WHAT 'NAME' is not ...``
    (the name shown escaped, so a newline in it cannot break the line)."""
    problem = name_problem(name)
    if problem is not None:
        raise error(f"{one_line(where)}: {what} {shown(name)} {problem}")
    return name


def shown(value) -> str:
    """A value quoted for a one-line message: control characters and newlines escaped."""
    return repr(value) if isinstance(value, str) else repr(str(value))


def invalid_names(column):
    """Which values of a string column break :data:`NAME_RULE` (nulls: False), vectorised."""
    ok = pc.and_(pc.match_substring_regex(column, rf"^{_NAME_PATTERN}\z"), pc.invert(pc.match_substring(column, "..")))
    return pc.and_kleene(pc.invert(ok), pc.is_valid(column))


def check_scenes_known(ids, known, where, what: str, dataset) -> None:
    """Refuse rows naming a scene ``dataset`` does not hold (one InputError line,
    ``WHERE: WHAT scene 'X', which is not in DATASET``; ``what`` e.g. "holds boxes of"). Every step that
    reads rows of a dataset's scenes (boxes, predictions, bank instances) checks them with this one
    rule, so such a row is refused everywhere rather than dropped by some readers."""
    unknown = set(ids).difference(known)
    if unknown:
        raise InputError(f"{one_line(where)}: {what} scene {shown(min(unknown))}, which is not in {one_line(dataset)}")


def check_shards_in_scenes(files, table: str, known, what: str, dataset, columns: tuple[str, ...] = ()) -> None:
    """:func:`check_scenes_known` for each shard of ``table`` in ``files``, reading only its scene_id
    (and ``columns``: their value rules apply on read), so the line names the shard holding the row."""
    from ss3dctl.engine.shards import read_shard

    for path in files:
        ids = read_shard(path, table, columns=["scene_id", *columns]).column("scene_id").to_pylist()
        check_scenes_known(ids, known, path, what, dataset)
