"""Files that must survive a crash at any moment (no ROS here)."""
from __future__ import annotations

import json
import math
import os
import tempfile

import yaml

__all__ = ['atomic_write_json', 'strict_json', 'finite_or_none', 'load_yaml_strict']


def finite_or_none(x):
    """``x`` with every non-finite float replaced by None (what a strict JSON file can hold)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite_or_none(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [finite_or_none(v) for v in x]
    return x


def strict_json(data) -> str:
    """JSON that every parser reads: a non-finite float (which ``json.dumps`` writes as the invalid
    ``NaN`` / ``Infinity``) is written as ``null``."""
    try:
        return json.dumps(data, allow_nan=False)
    except ValueError:
        return json.dumps(finite_or_none(data), allow_nan=False)


def atomic_write_json(path: str, data) -> None:
    """Write JSON so that a crash at any moment leaves either the old or the new file."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix='.tmp-', suffix='.json')
    try:
        with os.fdopen(fd, 'w') as f:
            f.write(strict_json(data))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses a mapping with a repeated key (PyYAML keeps the last silently)."""


def _mapping_without_duplicates(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f'duplicate key {key!r} (line {key_node.start_mark.line + 1})', key_node.start_mark)
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep=True)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping_without_duplicates)


def load_yaml_strict(text: str):
    """``yaml.safe_load`` that raises ``yaml.YAMLError`` on a duplicate key in any mapping."""
    return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
