"""A run's checkpoint on disk: a whole record now and then, and between them a journal of what changed.

A run checkpoints after every transition of its machine and before every irreversible act (a part released, a
bead started): a few hundred times a run. Rewriting the whole record each time (the sim world, every part's
pose, every placement, as JSON, synced) cost a dry run of the example 3-4 s. Now:

- ``checkpoint.json`` holds a whole record, written atomically (a temporary file, synced, then renamed), with a
  ``journal`` token naming the journal that continues it;
- ``checkpoint.jsonl`` holds, one line a checkpoint, what changed since the line before: ``{"journal": token,
  "set": [[path, value], ...], "del": [path, ...]}``, a path being the list of keys and list indices down to
  the value that changed (a list that grew at its end gets its new items; one that shrank is set whole). A
  line is one ``write`` to a file opened for appending;
- every :data:`COMPACT_EVERY` lines, when the journal has grown past the size of the record, and when the
  writer closes, the whole record is written again under a new token and the journal started afresh.

**Durability.** A line is in the kernel's cache as soon as it is written: a process killed at any instant
(``kill -9``) loses nothing written before. Only the checkpoints an irreversible act waits for
(``durable=True``: the intent before the act) and the whole records are synced to the disk, so that a power
cut can take back at most the transitions since the last act, never an act's intent. A journal line cut
short by a kill is the last line, and unfinished: it is ignored (it was being written when the process died,
so what it recorded had not happened). A compaction killed between its two steps leaves a journal whose
token is not the record's: its lines are already in the record, and ignored.

A finished run's folder (and one stopped by a signal) holds only ``checkpoint.json``, as before the journal.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path
from typing import Any

from cell.checkpoint import MAX_RUN_FILE_BYTES, read_run_file
from cell.runs import RunError, json_text, write_json_atomic
from recipes.loader import describe_read_error, read_text_file

RECORD = "checkpoint.json"
JOURNAL = "checkpoint.jsonl"
#: Lines of journal before the whole record is written again.
COMPACT_EVERY = 200


def _diff(old: Any, new: Any, path: list, sets: list, dels: list) -> None:
    """What turns plain JSON data ``old`` into ``new`` (both mappings, or both lists), as key paths (keys and list
    indices) to set and to delete. A list that grew by items at its end gets those items; one that changed
    length otherwise is set whole."""
    if isinstance(new, dict):
        for key, value in new.items():
            if key not in old:
                sets.append([[*path, key], value])
            elif value != old[key]:
                _changed(old[key], value, [*path, key], sets, dels)
        dels.extend([*path, key] for key in old if key not in new)
        return
    n = len(old)
    for i in range(min(n, len(new))):
        if new[i] != old[i]:
            _changed(old[i], new[i], [*path, i], sets, dels)
    sets.extend([[*path, i], new[i]] for i in range(n, len(new)))  # appended, in order


def _changed(old: Any, new: Any, path: list, sets: list, dels: list) -> None:
    if isinstance(new, dict) and isinstance(old, dict):
        _diff(old, new, path, sets, dels)
    elif isinstance(new, list) and isinstance(old, list) and len(new) >= len(old) and len(old) > 0:
        _diff(old, new, path, sets, dels)
    else:
        sets.append([path, new])


def _node(record: Any, keys: list) -> Any:
    node = record
    for key in keys:
        node = node[key]
    return node


def _apply(record: dict, sets: list, dels: list) -> None:
    for keys, value in sets:
        node = _node(record, keys[:-1])
        if isinstance(node, list) and keys[-1] == len(node):
            node.append(value)
        else:
            node[keys[-1]] = value
    for keys in dels:
        _node(record, keys[:-1]).pop(keys[-1], None)


class CheckpointWriter:
    """Writes a run folder's checkpoint (see the module docstring). Not thread-safe: the machine's thread only."""

    def __init__(self, folder: Path, compact_every: int = COMPACT_EVERY) -> None:
        self.folder = Path(folder)
        self.compact_every = compact_every
        self._last: dict | None = None  # the record as written, as plain JSON data
        self._token = ""
        self._fd: int | None = None
        self._lines = 0
        self._journal_bytes = 0
        self._record_bytes = 0

    def write(self, record: dict, durable: bool = False) -> None:
        """Checkpoint ``record`` (JSON-able: :func:`cell.runs.json_text`); synced to the disk with ``durable``."""
        text = json_text(record)
        plain = json.loads(text)  # what a reader gets back: the diff is taken between such records
        if self._last is None or self._lines >= self.compact_every or self._journal_bytes > self._record_bytes:
            self._compact(plain)
            return
        sets: list = []
        dels: list = []
        _diff(self._last, plain, [], sets, dels)
        if sets or dels:
            line = (json_text({"journal": self._token, "set": sets, "del": dels}) + "\n").encode()
            os.write(self._fd, line)
            self._lines += 1
            self._journal_bytes += len(line)
        if durable:
            os.fsync(self._fd)
        self._last = plain

    def _compact(self, plain: dict) -> None:
        """The whole record under a new token (synced), then a new, empty journal."""
        self.close_journal()
        self._token = uuid.uuid4().hex
        write_json_atomic(self.folder / RECORD, {**plain, "journal": self._token})
        self._record_bytes = (self.folder / RECORD).stat().st_size
        self._fd = os.open(
            self.folder / JOURNAL, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND | os.O_CLOEXEC, 0o644
        )
        self._lines = self._journal_bytes = 0
        self._last = plain

    def close_journal(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def close(self) -> None:
        """The whole record written again and the journal removed: a finished run's folder holds one file."""
        if self._last is None:
            return
        if self._lines:
            self._compact(self._last)
        self.close_journal()
        (self.folder / JOURNAL).unlink(missing_ok=True)


def read_checkpoint(run_dir: Path) -> object:
    """A run folder's checkpoint as the writer left it: ``checkpoint.json`` (read by
    :func:`cell.checkpoint.read_run_file`) with the lines of its journal applied. A journal line that is not what
    the writer writes (not its last line, or its last line ended) is a :class:`RunError` naming it."""
    record = read_run_file(run_dir, RECORD)
    path = Path(run_dir) / JOURNAL
    token = record.pop("journal", None) if isinstance(record, dict) else None
    if not isinstance(record, dict) or not path.exists():
        return record
    try:
        text = read_text_file(path, MAX_RUN_FILE_BYTES)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise RunError(f"{run_dir}: damaged run files ({JOURNAL}: {describe_read_error(exc)})") from None
    lines = text.split("\n")
    for n, line in enumerate(lines[:-1], start=1):  # the last piece: empty, or a line cut short by a kill
        try:
            entry = json.loads(line, parse_constant=lambda _name: None)
        except (ValueError, RecursionError):
            raise RunError(f"{run_dir}: damaged run files ({JOURNAL} line {n} is not JSON)") from None
        if not _entry_ok(entry):
            raise RunError(f"{run_dir}: damaged run files ({JOURNAL} line {n} is not a checkpoint's change)")
        if entry["journal"] != token:
            continue  # a journal the record was compacted from: already in it
        try:
            _apply(record, entry["set"], entry["del"])
        except (KeyError, IndexError, TypeError, AttributeError):
            raise RunError(f"{run_dir}: damaged run files ({JOURNAL} line {n} does not fit the record)") from None
    return record


def _entry_ok(entry: object) -> bool:
    def path_ok(p: object) -> bool:
        return (
            isinstance(p, list)
            and len(p) > 0
            and all(isinstance(k, (str, int)) and k is not False and k is not True for k in p)
        )

    return (
        isinstance(entry, dict)
        and isinstance(entry.get("journal"), str)
        and isinstance(entry.get("set"), list)
        and isinstance(entry.get("del"), list)
        and all(isinstance(s, list) and len(s) == 2 and path_ok(s[0]) for s in entry["set"])
        and all(path_ok(p) for p in entry["del"])
    )
