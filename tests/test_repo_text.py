"""The tracked text of the repository describes the code and its results, not how they were made:
no file names numbered work sittings or tickets. Results are dated, or name a commit or a machine."""
from __future__ import annotations

import os
import re
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Built from pieces so that this file does not match itself.
FORBIDDEN = re.compile("[Ss]ess" + "ion [0-9]" + "|" + "[Ii]ss" + "ue [0-9]")
BINARY_SUFFIXES = (".png", ".gif", ".jpg", ".jpeg", ".pdf", ".npz", ".npy", ".msgpack", ".ckpt",
                   ".pkl", ".zip", ".gz", ".whl")


def _tracked_files() -> list[str]:
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                             check=True).stdout
    except subprocess.CalledProcessError:
        pytest.skip("not a git checkout")
    return [p for p in out.decode("utf-8", "surrogateescape").split("\0") if p]


def _text(path: str) -> str | None:
    """The file's text, or None for binary data (by suffix, NUL bytes or invalid UTF-8)."""
    if path.lower().endswith(BINARY_SUFFIXES):
        return None
    full = os.path.join(ROOT, path)
    if not os.path.isfile(full):       # deleted in the work tree but still in the index
        return None
    with open(full, "rb") as f:
        data = f.read()
    if b"\0" in data:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


def test_no_tracked_text_names_development_rounds_or_tickets():
    hits = []
    for path in _tracked_files():
        text = _text(path)
        if text is None:
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if FORBIDDEN.search(line):
                hits.append(f"{path}:{number}: {line.strip()[:120]}")
    assert not hits, ("tracked text names development rounds or tickets (use a date, a commit "
                      "or the machine instead):\n" + "\n".join(hits))
