"""Message definitions as rosbag2 stores them: ros2msg text with nested types, and the type hash.

A rosbag2 connection carries the full definition of its message type (the type's own ``.msg``
text followed by the text of every type it nests, each behind an ``====...`` / ``MSG: pkg/Name``
separator line) and the type's ``RIHS01_...`` hash. ``rosbags.highlevel.AnyReader`` rebuilds its
typestore from that text and checks the hash, so a bag written with both needs no typestore to be
read.

Where they come from, in order:

1. the installed interface files of the ament index: ``<prefix>/share/<pkg>/msg/<Name>.msg`` for
   the text and the ``<Name>.json`` type description beside it (written by rosidl) for the hash,
   for every prefix of ``AMENT_PREFIX_PATH`` (the venv for the standard messages, ``install/`` for
   ``i2d_interfaces``);
2. for a type without installed files, the ROS 2 Jazzy typestore shipped with ``rosbags``.

ROS-free: only the file system and ``rosbags``.
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Iterable, Sequence

SEPARATOR = '=' * 80


class DefinitionError(LookupError):
    """A message type whose definition could not be found."""


@dataclass(frozen=True)
class MessageDefinition:
    msgtype: str
    """Normalised type name, ``pkg/msg/Name``."""
    text: str
    """ros2msg definition: the type's .msg text, then each nested type's behind a separator."""
    type_hash: str
    """``RIHS01_<sha256 hex>`` of the type description."""
    source: str
    """Where it came from: ``'ament'`` (installed .msg/.json files) or ``'rosbags'`` (typestore)."""
    rosbags_compatible: bool = True
    """rosbags computes the same hash from ``text`` (``AnyReader`` checks it on open)."""


def normalize_msgtype(name: str) -> str:
    """``pkg/Name`` or ``pkg/msg/Name`` -> ``pkg/msg/Name``."""
    parts = [p for p in name.strip().split('/') if p]
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or parts[1] != 'msg':
        raise DefinitionError(f'not a message type name: {name!r} (expected pkg/msg/Name)')
    return '/'.join(parts)


def ament_prefixes(env: str | None = None) -> list[Path]:
    """The prefixes of ``AMENT_PREFIX_PATH`` (or of ``env``), in search order."""
    value = os.environ.get('AMENT_PREFIX_PATH', '') if env is None else env
    return [Path(p) for p in value.split(os.pathsep) if p]


def _nested_types(typesdict: dict, msgtype: str) -> list[str]:
    """Names of the message types the fields of ``msgtype`` use, in field order, unique."""
    from rosbags.typesys.base import Nodetype

    names: list[str] = []
    _consts, fields = typesdict[msgtype]
    for _name, desc in fields:
        kind, rest = desc
        if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
            kind, rest = rest[0]
        if kind == Nodetype.NAME and rest not in names:
            names.append(rest)
    return names


class MessageDefinitions:
    """Looks up and caches :class:`MessageDefinition` s by type name."""

    def __init__(self, prefixes: Iterable[str | Path] | None = None):
        self.prefixes = ament_prefixes() if prefixes is None else [Path(p) for p in prefixes]
        self._cache: dict[str, MessageDefinition] = {}
        self._typestore = None

    def get(self, msgtype: str) -> MessageDefinition:
        msgtype = normalize_msgtype(msgtype)
        found = self._cache.get(msgtype)
        if found is None:
            found = self._from_ament(msgtype) or self._from_rosbags(msgtype)
            if found is None:
                searched = (', '.join(str(p) for p in self.prefixes)
                            or '(AMENT_PREFIX_PATH is empty)')
                raise DefinitionError(
                    f'no definition for {msgtype}: no share/<pkg>/msg/<Name>.msg under {searched} '
                    'and not in the rosbags ROS 2 Jazzy typestore')
            self._cache[msgtype] = found
        return found

    # -- installed interface files --------------------------------------------------------------
    def _interface_file(self, msgtype: str, suffix: str) -> Path | None:
        pkg, _, name = PurePosixPath(msgtype).parts
        for prefix in self.prefixes:
            path = prefix / 'share' / pkg / 'msg' / f'{name}{suffix}'
            if path.is_file():
                return path
        return None

    def _from_ament(self, msgtype: str) -> MessageDefinition | None:
        from rosbags.typesys.msg import get_types_from_msg

        texts: dict[str, str] = {}
        pending = [msgtype]
        while pending:  # depth-first over nested types; each type's text once
            name = pending.pop(0)
            if name in texts:
                continue
            path = self._interface_file(name, '.msg')
            if path is None:
                return None  # a type (or a nested one) not installed: let rosbags answer
            text = path.read_text(encoding='utf-8')
            texts[name] = text if text.endswith('\n') else text + '\n'
            nested = _nested_types(get_types_from_msg(texts[name], name), name)
            pending = [n for n in nested if n not in texts] + pending
        top = texts.pop(msgtype)
        full = top + ''.join(f'{SEPARATOR}\nMSG: {_ros1_style(n)}\n{t}' for n, t in texts.items())
        official = self._hash_from_json(msgtype)
        if official is None:
            return MessageDefinition(msgtype, full, hash_of_definition(msgtype, full), 'ament')
        compatible = hash_of_definition(msgtype, full) == official
        if not compatible:
            # rosbags hashes the deprecated .msg type ``char`` differently from rosidl, for which
            # it is an alias of uint8 (the generated .idl says uint8; same CDR byte). Spelling it
            # uint8 keeps the official hash and makes the text hash to it in rosbags as well.
            spelled = _char_as_uint8(full)
            if spelled != full and hash_of_definition(msgtype, spelled) == official:
                full, compatible = spelled, True
        return MessageDefinition(msgtype, full, official, 'ament', compatible)

    def _hash_from_json(self, msgtype: str) -> str | None:
        path = self._interface_file(msgtype, '.json')
        if path is None:
            return None
        try:
            data = json.loads(path.read_text(encoding='utf-8'))
        except (OSError, ValueError):
            return None
        for entry in data.get('type_hashes', ()):
            if entry.get('type_name') == msgtype:
                return entry.get('hash_string')
        return None

    # -- rosbags' bundled typestore -------------------------------------------------------------
    def _from_rosbags(self, msgtype: str) -> MessageDefinition | None:
        if self._typestore is None:
            from rosbags.typesys import Stores, get_typestore

            self._typestore = get_typestore(Stores.ROS2_JAZZY)
        if msgtype not in self._typestore.fielddefs:
            return None
        text, _ = self._typestore.generate_msgdef(msgtype, ros_version=2)
        return MessageDefinition(msgtype, text, self._typestore.hash_rihs01(msgtype), 'rosbags')


_CHAR_FIELD = re.compile(r'^([ \t]*)char(?=[ \t\[<])', re.MULTILINE)


def _char_as_uint8(text: str) -> str:
    """Field and constant lines of type ``char`` / ``char[N]`` / ``char[]`` spelled ``uint8``."""
    return _CHAR_FIELD.sub(r'\1uint8', text)


def _ros1_style(msgtype: str) -> str:
    """``pkg/msg/Name`` -> ``pkg/Name``, the form rosbag2 and rosbags use after ``MSG:``."""
    pkg, _, name = PurePosixPath(msgtype).parts
    return f'{pkg}/{name}'


def hash_of_definition(msgtype: str, text: str) -> str:
    """RIHS01 hash of a ros2msg definition (with its nested types), computed by rosbags."""
    from rosbags.typesys import Stores, get_typestore
    from rosbags.typesys.msg import get_types_from_msg

    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(text, normalize_msgtype(msgtype)))
    return store.hash_rihs01(normalize_msgtype(msgtype))


def installed_message_types(prefixes: Sequence[str | Path] | None = None) -> list[str]:
    """Every ``pkg/msg/Name`` with a .msg file under the prefixes (first prefix wins)."""
    seen: dict[str, None] = {}
    for prefix in ament_prefixes() if prefixes is None else [Path(p) for p in prefixes]:
        for path in sorted(Path(prefix, 'share').glob('*/msg/*.msg')):
            seen.setdefault(f'{path.parent.parent.name}/msg/{path.stem}', None)
    return list(seen)
