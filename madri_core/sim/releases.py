"""The simulator's released versions and the commit of this repository that makes each one.

Every simulated dataset's `dataset.json` names the simulator version (`generator`) and the commit that made it
(`commit`). Reading a dataset made by another version than this checkout's says so once, naming the commit that
makes it again; CHANGELOG.md says what changed between versions. Each commit is also tagged `sim-v<version>`."""
from __future__ import annotations

import json
import sys
from functools import lru_cache
from pathlib import Path

from .. import __version__

# version -> the last commit whose simulator is that version (git checkout it, then `make dataset`)
RELEASES = {
    "0.1.0": "7c281166885c1791623ce3d6ec4a23a339502375",
    "0.2.0": "43c3a38630851ff4fdb738eacd18e365a2970d0d",
    "0.3.0": "d89a88aaa034defda14544fb970765eeed38b2fa",
    "0.3.1": "69d1564c51546ee1df616344845790bc4f5b3a14",
    "0.4.0": "cb91ff8e99222b7672d480e7125b0467cf4b1fe5",
}


def version_note(ident: dict, root: Path) -> str | None:
    """The note to print for a dataset whose `dataset.json` is `ident`: None when this checkout's simulator made it
    (or it is not a simulated dataset)."""
    version = str(ident.get("generator", ""))
    if not version or version == __version__:
        return None
    commit = str(ident.get("commit") or RELEASES.get(version, "")) or "unknown"
    return (f"madri: note: {root} was made by simulator v{version} (commit {commit[:12]}; tag sim-v{version}); this "
            f"checkout's simulator is v{__version__}. `git checkout {commit[:12]}` makes v{version} again; "
            f"`madri simulate --force` remakes the dataset as v{__version__} (CHANGELOG.md: what changed)")


@lru_cache(maxsize=None)
def note_once(root: Path) -> None:
    """Print `version_note` for the dataset at `root` once per process."""
    try:
        ident = json.loads((root / "dataset.json").read_text())
    except (OSError, ValueError):
        return  # recordings of a real cell, or a dataset.json this check cannot read: nothing to say
    note = version_note(ident, root) if isinstance(ident, dict) else None
    if note:
        print(note, file=sys.stderr)
