"""Output paths, checked and created before any work: a bad ``--out``, ``--plot`` or ``--animate`` costs nothing.

Every command that writes files calls these first, so a path that cannot be
written is refused with one line before the run, not after it.  Writes
that replace a result go through :func:`write_atomic` (a temporary file in
the same folder, then a rename), so a killed run never leaves half a file.
"""
from __future__ import annotations

import json
import os
import tempfile


def prepare_dir(path: str, flag: str = "--out") -> str:
    """Create folder ``path`` if needed and prove it writable (a probe file is made and removed); returns it."""
    if not isinstance(path, str) or not path:
        raise ValueError(f"{flag} must be a folder path, got {path!r}")
    if os.path.exists(path) and not os.path.isdir(path):
        raise ValueError(f"{flag} {path}: exists and is not a folder")
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-probe-"):
            pass
    except OSError as e:
        raise ValueError(f"{flag} {path}: cannot write there ({e.strerror or e})") from None
    return path


def check_file(path: str, suffix: str, flag: str) -> str:
    """``path`` must end in ``suffix`` (e.g. ``.png``), not be a folder, and be writable in an existing folder."""
    if not isinstance(path, str) or not path:
        raise ValueError(f"{flag} must be a file path ending in {suffix}, got {path!r}")
    if not path.lower().endswith(suffix):
        raise ValueError(f"{flag} {path}: the file must end in {suffix} (it is written as {suffix[1:].upper()})")
    if os.path.isdir(path):
        raise ValueError(f"{flag} {path}: is a folder; give a file name ending in {suffix}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        what = "is not a folder" if os.path.exists(folder) else "does not exist"
        raise ValueError(f"{flag} {path}: its folder {folder} {what}")
    prepare_dir(folder, flag)
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path}: exists and is not writable")
    return path


def write_atomic(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in its folder and a rename."""
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{os.path.basename(path)}.")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, _mode(path))  # mkstemp makes it private; a result file gets the usual permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _mode(path: str) -> int:
    """The permissions a written file gets: those of the file it replaces, else 0o666 less the umask."""
    try:
        return os.stat(path).st_mode & 0o777
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


def write_json(path: str, obj) -> None:
    """:func:`write_atomic` of ``obj`` as indented JSON."""
    write_atomic(path, json.dumps(obj, indent=2))
