"""Message classes by type name (rosidl_runtime_py is not on PyPI)."""
from __future__ import annotations

import importlib


def import_message_type(msgtype: str):
    """``pkg/msg/Name`` (or ``pkg/Name``) -> the generated Python message class.

    Raises ValueError naming the type when it is malformed or cannot be imported.
    """
    parts = msgtype.strip().split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'not a message type: {msgtype!r} (expected pkg/msg/Name)')
    try:
        return getattr(importlib.import_module(f'{parts[0]}.{parts[1]}'), parts[2])
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'cannot import message type {msgtype}: {exc}') from None
