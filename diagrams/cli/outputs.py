"""What a command writes into its --out folder, so that nothing a user made is ever lost.

A run's outputs are listed in the folder's manifest (``MANIFEST``: the command and every file and folder
the run writes or made, recorded before it writes them, so a run killed half-way still has one).
``OutputPlan`` is used in two steps:

- ``check()`` (writes nothing): the folder, if it exists, is a folder; the nearest existing parent is
  writable; a non-empty folder is refused without ``overwrite``; with it, the files the earlier run's
  manifest lists are the ones that will go, except any inside an input of the new run, and a new output
  that would replace a file no manifest lists is refused.
- ``commit()``, once the new run has been validated (its scenario, inputs and, on hardware, the robot's
  status): removes the earlier run's files, then the folders it made if they are empty (never a folder it
  did not make, never the --out folder itself), creates --out and writes the new manifest.

A refused command therefore leaves no folder and no file behind, and an earlier run is gone only when a
new one really starts. Tested in tests/test_cli_outputs.py.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path

from lapclip.diagrams.cli.errors import UserError

MANIFEST = ".lapclip-outputs.json"


def _tmp_names(name: str) -> list[str]:
    """A file and the temporary names it is written through (procedure._write_atomic, repair_log)."""
    p = Path(name)
    return [name, str(p.with_name(f".{p.name}.tmp"))]


def read_manifest(folder: Path) -> dict | None:
    """The manifest of ``folder`` ({"command", "files", "dirs"}), None when there is none or it is unreadable."""
    try:
        data = json.loads((folder / MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("files"), list):
        return None
    return data


def _inside(path: Path, roots: Iterable[Path]) -> bool:
    path = path.resolve()
    return any(path == r or r in path.parents for r in roots)


class OutputPlan:
    """The outputs of one run in ``out`` (module docstring). ``files``: paths relative to ``out`` the run
    writes (their temporary names are added); ``inputs``: paths the run reads (never removed); ``flag``:
    how the user named the folder (for messages)."""

    def __init__(self, out: str | Path, files: Iterable[str], *, command: str, overwrite: bool = False,
                 inputs: Iterable[str | Path] = (), flag: str = "--out"):
        self.out = Path(out)
        self.files = sorted({t for f in files for t in _tmp_names(str(f))})
        self.command = command
        self.overwrite = overwrite
        self.inputs = [Path(p).resolve() for p in inputs if p]
        self.flag = flag
        self.remove: list[str] = []
        self.remove_dirs: list[str] = []
        self.checked = False

    @property
    def dirs(self) -> list[str]:
        """The sub-folders the run's files need."""
        found = set()
        for f in self.files:
            for parent in Path(f).parents:
                if str(parent) != ".":
                    found.add(str(parent))
        return sorted(found)

    def check(self) -> OutputPlan:
        """Refuses (UserError, one line) what the run may not do; writes nothing."""
        out, flag = self.out, self.flag
        if out.exists() and not out.is_dir():
            raise UserError(f"{flag} {out} is a file, not a folder")
        parent = out
        while not parent.exists():
            parent = parent.parent
        if not os.access(parent, os.W_OK | os.X_OK):
            raise UserError(f"cannot write to {flag} {out}: {parent} is not writable")
        entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
        for f in self.files:
            if _inside(out / f, self.inputs):
                raise UserError(f"{flag} {out}: the run would write {out / f}, inside one of its own inputs")
        if not entries:
            self.checked = True
            return self
        if not self.overwrite:
            raise UserError(f"{flag} {out} is not empty (an earlier run?); choose another folder or add "
                            "--overwrite to replace the run in it")
        earlier = read_manifest(out) or {"files": [], "dirs": []}
        self.remove = [f for f in earlier["files"] if (out / f).exists() and not _inside(out / f, self.inputs)]
        self.remove_dirs = [d for d in earlier.get("dirs", []) if not _inside(out / d, self.inputs)]
        for f in self.files:
            if (out / f).exists() and f not in self.remove:
                raise UserError(f"{flag} {out}: --overwrite would replace {out / f}, which no earlier run there "
                                f"wrote (not in its {MANIFEST}); move it away first")
        self.checked = True
        return self

    def commit(self) -> Path:
        """Removes the earlier run's files (and its empty folders), creates --out, writes the manifest."""
        if not self.checked:
            self.check()
        out = self.out
        for f in self.remove:
            (out / f).unlink(missing_ok=True)
        for d in sorted(self.remove_dirs, key=lambda d: -len(Path(d).parts)):
            try:
                (out / d).rmdir()
            except OSError:   # not empty (the user's files) or gone: left as it is
                pass
        made = [d for d in self.dirs if not (out / d).exists()]
        try:
            out.mkdir(parents=True, exist_ok=True)
            for d in made:
                (out / d).mkdir(parents=True, exist_ok=True)
            (out / MANIFEST).write_text(json.dumps({"command": self.command, "files": self.files, "dirs": made},
                                                   indent=1))
        except OSError as e:
            raise UserError(f"cannot write to {self.flag} {out}: {e.strerror or e}") from None
        return out

    @property
    def removes_nothing(self) -> bool:
        return not self.remove


def refuse_unwritable_file(path: str | Path, flag: str) -> None:
    """Before the work: a single output file's folder must be writable (or creatable), and the path not a
    folder. Writes nothing."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{flag} {p} is a folder, not a file")
    parent = p.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"cannot write {flag} {p}: {parent} is not a writable folder")
