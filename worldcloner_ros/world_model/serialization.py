"""JSON Schema validation of serialised rule sets (msg_schemas/rule_set.schema.json)."""

from __future__ import annotations

import json
import os
import secrets
import sys
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import jsonschema

RULE_SET_SCHEMA_FILE = "rule_set.schema.json"
#: Where the schemas live: the source tree, then a colcon / pip install's share folder.
SCHEMA_DIRS = (
    Path(__file__).resolve().parents[2] / "msg_schemas",
    Path(sys.prefix) / "share" / "worldcloner_ros" / "msg_schemas",
)


@lru_cache(maxsize=None)
def rule_set_validator() -> jsonschema.Draft202012Validator:
    for folder in SCHEMA_DIRS:
        path = folder / RULE_SET_SCHEMA_FILE
        if path.is_file():
            schema = json.loads(path.read_text())
            jsonschema.Draft202012Validator.check_schema(schema)
            return jsonschema.Draft202012Validator(schema)
    raise FileNotFoundError(f"{RULE_SET_SCHEMA_FILE} not found in {[str(d) for d in SCHEMA_DIRS]}")


def validate_rule_set(data: Mapping[str, Any]) -> None:
    """Raise ValueError naming the first offending field if ``data`` is not a rule_set/1."""
    error = jsonschema.exceptions.best_match(rule_set_validator().iter_errors(data))
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(top level)"
        raise ValueError(f"invalid rule_set/1 JSON at {where}: {error.message}")


def write_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to a temp file beside ``path``, fsync, then rename over it.

    A reader (or a restart after kill -9) sees the old file or the new one, never half of one.
    The temp file is created like any file (mode 0666 less the umask), not mkstemp's 0600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")
    fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
