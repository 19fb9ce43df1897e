"""The one YAML loader. Every file kincell reads (robot model, plan, cell config, calibration.yaml,
recalibration baseline) goes through ``load_located``, so every file gets the same protections,
and every value keeps the line and column it came from, so errors can name the spot.

Refused, each as an ``InputError`` at ``file:line:column`` (field ``document`` for the file as a
whole, else the dotted path of the value):

* anything but a regular file: a directory, a FIFO (reading it would block until some writer
  appears), a device (``/dev/zero`` never ends), a socket;
* files over ``MAX_BYTES``. PyYAML's pure-Python parser (the one that refuses, and the reader
  where libyaml is not built) reads ~0.3 MB/s and holds ~90 bytes of node objects per byte of
  text; 2 MiB bounds any refused or accepted file to seconds and a few hundred MB, while the
  largest file kincell writes, a plan, is ~72 bytes per configuration (10 000 configurations, a
  hundred times a real campaign, are 0.7 MB);
* binary content (a NUL byte) and text that is not UTF-8; a byte order mark is dropped;
* YAML syntax errors, with the parser's own explanation;
* nesting deeper than ``MAX_DEPTH`` (the composer recurses once per level: ten thousand ``[``
  would end in a RecursionError, not an answer);
* more than ``MAX_NODES`` values, counting every expansion of an alias, so a "billion laughs"
  file is refused after a bounded amount of work and memory;
* a key repeated in a mapping (YAML lets the second silently win), keys that are not strings,
  merge keys (``<<``), tags other than plain mappings, lists and scalars (``!!python/...``), an
  alias inside itself;
* integers beyond 64 bits (Python would refuse to convert those over 4300 digits with a
  ValueError; no value in these files needs more than int64).

Not refused here: ``.inf`` and ``.nan``. Where a finite number is meant the schema type says so
(``solver.schema.Finite``); a file may legitimately record an infinite condition number. The
schemas themselves (pydantic, ``solver.schema``, which stands on this module) validate the loaded
data: ``solver.schema.validate(doc, Model)``.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from solver.errors import InputError
from solver.fileio import read_input_bytes

Where = tuple[str | int, ...]
Position = tuple[int, int]          # (line, column), both from 1

MAX_BYTES = 2 * 1024 * 1024         # see the module docstring for the reasoning
MAX_NODES = 200_000                 # values, aliases expanded; a 100-configuration plan has ~1000
MAX_DEPTH = 64                      # nesting levels; kincell's files use at most 6
MAX_INT_BITS = 64                   # signed: -2**63 .. 2**63 - 1
DOCUMENT = "document"               # the field named by errors about the file as a whole

_MAP, _SEQ = "tag:yaml.org,2002:map", "tag:yaml.org,2002:seq"
_INT, _MERGE = "tag:yaml.org,2002:int", "tag:yaml.org,2002:merge"
_SCALAR_TAGS = frozenset(f"tag:yaml.org,2002:{t}" for t in ("null", "bool", "int", "float", "str", "timestamp"))
_PLAIN = "only plain mappings, lists and scalars are read"


def field_name(where: Where) -> str:
    """A location as errors name it: ``joints.3.d`` (list items count from 1, as people count
    joints), or ``document`` for the file as a whole."""
    return ".".join(str(w + 1) if isinstance(w, int) else str(w) for w in where) if where else DOCUMENT


class LocatedYaml:
    """A loaded YAML document, the line and column of every mapping key and list item, and its
    text (what a campaign freezes as its copy of the plan)."""

    def __init__(self, path: str | Path, data: Any, positions: dict[Where, Position], prefix: Where = (),
                 text: str = "") -> None:
        self.path = str(path)
        self.data = data
        self.text = text
        self._positions = positions
        self._prefix = prefix

    def sub(self, *where: str | int) -> "LocatedYaml":
        """The part of the document at ``where``, still reporting its lines and full field names."""
        data = self.data
        for key in where:
            data = data[key]
        return LocatedYaml(self.path, data, self._positions, self._prefix + tuple(where), self.text)

    def position(self, *where: str | int) -> Position | None:
        """(line, column) of the deepest known node on the path ``where`` (falls back to its
        parents: a missing key is reported where its mapping is)."""
        key: Where = self._prefix + tuple(where)
        while key not in self._positions and key:
            key = key[:-1]
        return self._positions.get(key)

    def line(self, *where: str | int) -> int | None:
        position = self.position(*where)
        return None if position is None else position[0]

    def column(self, *where: str | int) -> int | None:
        position = self.position(*where)
        return None if position is None else position[1]

    def error(self, message: str, *where: str | int) -> InputError:
        """InputError at ``where``, with its line, column and field (``joints.3.d``)."""
        position = self.position(*where)
        line, column = position if position is not None else (None, None)
        return InputError(self.path, message, line=line, column=column,
                          field=field_name(self._prefix + tuple(where)))


def load_located(path: str | Path, text: str | bytes | None = None) -> LocatedYaml:
    """Read, check and parse the YAML file at ``path`` (or ``text`` said to come from it). An
    empty document loads as ``None``; everything in the module docstring is refused."""
    raw = read_input_bytes(path, MAX_BYTES, lambda size: _too_big(Path(path), size)) if text is None else text.encode("utf-8") if isinstance(text, str) else text
    if len(raw) > MAX_BYTES:
        raise _too_big(Path(path), len(raw))
    decoded = _decode(path, raw)
    node = _compose(path, decoded)
    if node is None:
        return LocatedYaml(path, None, {(): (1, 1)}, text=decoded)
    walk = _Walk(path)
    data = walk.value(node, (), 1)
    return LocatedYaml(path, data, walk.positions, text=decoded)


# ------------------------------------------------------------------------------- the bytes

def _too_big(path: Path, size: int) -> InputError:
    return InputError(path, f"{size} bytes is more than the {MAX_BYTES // 2**20} MiB a kincell YAML file may have "
                      "(a plan of 10 000 configurations is 0.7 MB)", line=1, column=1, field=DOCUMENT)


def _decode(path: str | Path, raw: bytes) -> str:
    """UTF-8 text without its byte order mark; binary and other encodings are refused at the
    first offending byte."""
    bad = [raw.find(b"\x00")] if b"\x00" in raw else []
    text = ""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        bad.append(exc.start)
    if bad:
        at = min(bad)
        what = "binary content" if b"\x00" in raw else "not UTF-8"
        line_start = raw.rfind(b"\n", 0, at) + 1
        raise InputError(path, f"not a YAML text file: {what} (byte 0x{raw[at]:02x} at offset {at}); kincell "
                         "reads UTF-8 YAML text", line=raw.count(b"\n", 0, at) + 1, column=at - line_start + 1,
                         field=DOCUMENT)
    return text.removeprefix("\ufeff")


# ----------------------------------------------------------------------------- the parse

class _Refused(Exception):
    def __init__(self, message: str, mark: yaml.Mark | None) -> None:
        super().__init__(message)
        self.message, self.mark = message, mark


class _BoundedLoader(yaml.SafeLoader):
    """The safe loader's composer, stopped at MAX_DEPTH levels of nesting and MAX_NODES nodes
    (before alias expansion; the walk counts expanded values)."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self.depth = 0
        self.nodes = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        self.depth += 1
        self.nodes += 1
        if self.depth > MAX_DEPTH:
            raise _Refused(f"nested more than {MAX_DEPTH} levels deep; kincell files nest a few levels",
                           self.peek_event().start_mark)
        if self.nodes > MAX_NODES:
            raise _Refused(f"more than {MAX_NODES} values; no kincell file is that large",
                           self.peek_event().start_mark)
        try:
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1


def _compose(path: str | Path, text: str) -> yaml.Node | None:
    fast = _compose_in_c(text)
    return fast if fast is not _REFUSED else _compose_in_python(path, text)


_REFUSED = object()
_STARTS = (yaml.MappingStartEvent, yaml.SequenceStartEvent)
_ENDS = (yaml.MappingEndEvent, yaml.SequenceEndEvent)
_LEAVES = (yaml.ScalarEvent, yaml.AliasEvent)


def _compose_in_c(text: str) -> Any:
    """The node tree by libyaml, where PyYAML was built with it (~12x faster: a robot file 6 ->
    0.5 ms), or ``_REFUSED`` for anything short of a clean parse well inside the bounds: the
    pure-Python composer then reads it again and is the one that refuses, with its messages.
    Control characters (PyYAML's reader refuses them; libyaml does too) and nesting or node
    counts near the bounds, counted on libyaml's events first, go to it as well, so libyaml
    accepts nothing the Python composer would refuse."""
    loader_class = getattr(yaml, "CSafeLoader", None)
    if loader_class is None or yaml.reader.Reader.NON_PRINTABLE.search(text):
        return _REFUSED
    try:
        depth = deepest = nodes = 0
        for event in yaml.parse(text, Loader=loader_class):
            if isinstance(event, _STARTS):
                depth += 1
                nodes += 1
                deepest = max(deepest, depth)
            elif isinstance(event, _ENDS):
                depth -= 1
            elif isinstance(event, _LEAVES):
                nodes += 1
                deepest = max(deepest, depth + 1)
        if deepest >= MAX_DEPTH or nodes >= MAX_NODES:
            return _REFUSED
        loader = loader_class(text)
        try:
            return loader.get_single_node()
        finally:
            loader.dispose()
    except yaml.YAMLError:
        return _REFUSED


def _compose_in_python(path: str | Path, text: str) -> yaml.Node | None:
    loader = None
    try:
        loader = _BoundedLoader(text)            # the reader already refuses control characters
        return loader.get_single_node()
    except _Refused as exc:
        line, column = _mark(exc.mark)
        raise InputError(path, exc.message, line=line, column=column, field=_section(text, line)) from None
    except yaml.YAMLError as exc:
        raise _syntax_error(path, text, exc) from None
    finally:
        if loader is not None:
            loader.dispose()


def _mark(mark: yaml.Mark | None) -> Position:
    return (1, 1) if mark is None else (mark.line + 1, mark.column + 1)


def _syntax_error(path: str | Path, text: str, exc: yaml.YAMLError) -> InputError:
    """The parser's explanation at its line and column. The field: for a broken flow collection
    (``{...}``, ``[...]``) the top-level section it began in; otherwise the key written on the
    offending line, or the section that line is in."""
    if isinstance(exc, yaml.reader.ReaderError):          # a control character, say
        line = text.count("\n", 0, exc.position) + 1
        column = exc.position - (text.rfind("\n", 0, exc.position) + 1) + 1
        return InputError(path, f"not valid YAML: {exc.reason} (character #x{exc.character:04x})", line=line,
                          column=column, field=_key_on(text, line) or _section(text, line))
    mark = getattr(exc, "problem_mark", None)
    context_mark = getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc)
    context = getattr(exc, "context", None)
    if context and context_mark is not None:
        problem = f"{problem} ({context} that began on line {context_mark.line + 1})"
    line, column = _mark(mark)
    if context_mark is not None and "flow" in (context or ""):
        field = _section(text, context_mark.line + 1)
    elif mark is not None:
        field = _key_on(text, line) or _section(text, line)
    else:
        field = DOCUMENT
    return InputError(path, f"not valid YAML: {problem}", line=line, column=column, field=field)


_TOP_KEY = re.compile(r"""^(?:"([^"]+)"|'([^']+)'|([^\s#'"\-{}\[\]?:][^:#]*?))\s*:(?:\s|$)""")


def _key_on(text: str, line: int) -> str | None:
    """The key written on ``line`` (1-based), whatever its indentation, or None."""
    rows = text.splitlines()
    if not 1 <= line <= len(rows):
        return None
    m = _TOP_KEY.match(rows[line - 1].lstrip(" \t-").lstrip())
    return next(g for g in m.groups() if g) if m else None


def _section(text: str, line: int) -> str:
    """The last top-level key at or above ``line`` (1-based), or ``document``."""
    for row in reversed(text.splitlines()[:line]):
        m = _TOP_KEY.match(row)
        if m:
            return next(g for g in m.groups() if g)
    return DOCUMENT


# ------------------------------------------------------------------------------ the walk

class _Walk:
    """One pass over the composed node graph: builds the Python data, records the position of
    every key and item, and refuses what the parser lets through (module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = path
        self.constructor = yaml.constructor.SafeConstructor()
        self.positions: dict[Where, Position] = {}
        self.open: set[int] = set()          # collections being walked: an alias back into one recurses
        self.count = 0
        self.top: tuple[str, Position] = (DOCUMENT, (1, 1))   # the top-level key being walked

    def fail(self, message: str, node: yaml.Node, where: Where, at_node: bool = False) -> InputError:
        """InputError about ``node`` at ``where``: reported, as every error is, at the key (or
        list item) that names the field; at the node itself if ``at_node`` or it has no key."""
        position = None if at_node else self.positions.get(where)
        line, column = position or _mark(node.start_mark)
        return InputError(self.path, message, line=line, column=column, field=field_name(where))

    def value(self, node: yaml.Node, where: Where, depth: int) -> Any:
        if not where:
            self.positions[()] = _mark(node.start_mark)
        self.count += 1
        if self.count > MAX_NODES or depth > MAX_DEPTH:
            # an expanded alias has no position of its own: report at the top-level key
            what = (f"more than {MAX_NODES} values" if self.count > MAX_NODES
                    else f"nested more than {MAX_DEPTH} levels deep")
            key, (line, column) = self.top
            raise InputError(self.path, f"{what} once aliases are expanded; no kincell file is that large",
                             line=line, column=column, field=key)
        if id(node) in self.open:
            raise self.fail("an alias that contains itself", node, where)
        if isinstance(node, yaml.ScalarNode):
            return self.scalar(node, where)
        if node.tag not in (_MAP, _SEQ):
            raise self.fail(f"unsupported YAML tag {node.tag!r}; {_PLAIN}", node, where)
        self.open.add(id(node))
        try:
            if isinstance(node, yaml.MappingNode):
                return self.mapping(node, where, depth)
            out = []
            for i, item in enumerate(node.value):
                self.positions[where + (i,)] = _mark(item.start_mark)
                out.append(self.value(item, where + (i,), depth + 1))
            return out
        finally:
            self.open.discard(id(node))

    def mapping(self, node: yaml.MappingNode, where: Where, depth: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        seen: dict[str, int] = {}
        for key_node, value_node in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                raise self.fail("keys must be plain names", key_node, where, at_node=True)
            if key_node.tag == _MERGE:
                raise self.fail("merge keys (<<) are not supported; write the keys out", key_node, where, at_node=True)
            key = self.scalar(key_node, where, at_node=True)
            if not isinstance(key, str):
                raise self.fail(f"keys must be names, got {key!r}", key_node, where, at_node=True)
            here = where + (key,)
            if key in seen:
                raise self.fail(f"duplicate key {key!r} (also on line {seen[key]}); the second would silently "
                                "replace the first", key_node, here, at_node=True)
            position = _mark(key_node.start_mark)
            seen[key] = position[0]
            self.positions[here] = position
            if not where:
                self.top = (key, position)
            out[key] = self.value(value_node, here, depth + 1)
        return out

    def scalar(self, node: yaml.ScalarNode, where: Where, at_node: bool = False) -> Any:
        if node.tag not in _SCALAR_TAGS:
            raise self.fail(f"unsupported YAML tag {node.tag!r}; {_PLAIN}", node, where, at_node)
        if node.tag == _INT and len(node.value) > 2 * MAX_INT_BITS:      # never convert a huge literal
            raise self.fail(f"integer of {len(node.value)} characters is out of range (at most {MAX_INT_BITS} "
                            "bits)", node, where, at_node)
        try:
            value = self.constructor.yaml_constructors[node.tag](self.constructor, node)
        except (yaml.YAMLError, ValueError, OverflowError) as exc:      # e.g. the date 2024-13-45
            problem = getattr(exc, "problem", None) or str(exc)
            raise self.fail(f"not a valid {node.tag.rsplit(':', 1)[-1]}: {problem}", node, where, at_node) from None
        if node.tag == _INT and not -(2 ** (MAX_INT_BITS - 1)) <= value < 2 ** (MAX_INT_BITS - 1):
            raise self.fail(f"integer {node.value} is out of range (at most {MAX_INT_BITS} bits)", node, where,
                            at_node)
        return value
