"""Reading a results folder's ``config.json``: one reader, checked, for every command.

A damaged file that is still JSON (an identity that is a list, a root that is an object, an array
nested 100,000 deep) is as unreadable as a truncated one: :func:`read_run_config` says so in one
line, and each command decides what that means (``complete`` refuses the folder, ``report`` and
``consistency`` go on without it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from kittishape.errors import UserError
from kittishape.formats.kitti import read_text

# identity keys and their types, where present (older runs lack some)
_TYPES: dict[str, tuple[type, ...]] = {
    "seq": (int,), "root": (str,), "split": (str,), "method": (str,),
    "tracks": (str, type(None)), "weights": (str, type(None)), "seed": (int,),
}


def read_run_config(path: Path) -> dict[str, Any]:
    """``config.json``'s object, with ``identity`` a dict whose known keys have their types.

    Raises:
        UserError: naming the file: unreadable, not JSON, nested too deeply, or not of the
            shape kittishape writes.
    """
    path = Path(path)
    text = read_text(path, "run config")
    try:
        cfg = json.loads(text)
    except (ValueError, RecursionError) as e:
        why = "nested too deeply" if isinstance(e, RecursionError) else "not JSON"
        raise UserError(f"{path} is unreadable ({why})") from None
    ident = cfg.get("identity") if isinstance(cfg, dict) else None
    if not isinstance(ident, dict):
        raise UserError(f"{path} is unreadable (no identity object)")
    bad = [k for k, types in _TYPES.items() if k in ident
           and (not isinstance(ident[k], types) or isinstance(ident[k], bool))]
    if bad:
        raise UserError(f"{path} is unreadable (identity {', '.join(bad)} of the wrong type)")
    return cfg
