"""Message types by name ("pkg/msg/Type"), without rosidl_runtime_py (not on PyPI)."""
from __future__ import annotations

import importlib

__all__ = ['message_class', 'type_name']


def message_class(name: str):
    """The Python class of a ROS message type such as ``geometry_msgs/msg/Twist``.

    Raises ``ValueError`` naming the type when it is malformed or not installed.
    """
    parts = str(name).strip().split('/')
    if len(parts) == 2:  # also accept the short form pkg/Type
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or parts[1] != 'msg' or not all(parts):
        raise ValueError(f"message type must look like 'pkg/msg/Type', got {name!r}")
    pkg, _, typ = parts
    try:
        module = importlib.import_module(f'{pkg}.msg')
        cls = getattr(module, typ)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f'message type {name!r} is not installed ({exc})') from None
    return cls


def type_name(msg_or_cls) -> str:
    """``pkg/msg/Type`` of a message instance or class."""
    cls = msg_or_cls if isinstance(msg_or_cls, type) else type(msg_or_cls)
    pkg = cls.__module__.split('.')[0]
    return f'{pkg}/msg/{cls.__name__}'
