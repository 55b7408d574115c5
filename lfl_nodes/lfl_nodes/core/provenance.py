"""Which code produced a result: the repository's commit, for results files and checkpoint headers.
ROS-free (core/ and bench/ both use it)."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

_HERE = Path(__file__).resolve().parent


def _git(*args: str, cwd: Path) -> str:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, cwd=cwd, timeout=30)
    except (OSError, subprocess.TimeoutExpired):  # no git, or a directory that is gone
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def repo_root() -> Path:
    """$LFL_ROOT, else the git work tree this package lives in, else the current directory."""
    env = os.environ.get("LFL_ROOT")
    if env:
        return Path(env)
    return Path(_git("rev-parse", "--show-toplevel", cwd=_HERE) or ".")


def shown_path(path: str | Path) -> str:
    """``path`` as results name it: relative to the checkout where it is inside it (a result names
    the file, not this machine), else absolute."""
    p, root = Path(path).resolve(), repo_root().resolve()
    return str(p.relative_to(root)) if p.is_relative_to(root) else str(p)


def git_commit() -> str:
    """The short commit of HEAD, with "-dirty" when tracked code differs from it; "unknown"
    outside a git work tree. Committed results (docs/results) and the README's generated results
    table do not change the code that writes them: a bench that resumes, or a second bench run in
    the same tree, rewrites them and must not call its next result -dirty."""
    root = repo_root()
    head = _git("rev-parse", "--short", "HEAD", cwd=root)
    if not head:
        return "unknown"
    results = (":(exclude)docs/results", ":(exclude)README.md")
    dirty = _git("status", "--porcelain", "--untracked-files=no", "--", ".", *results, cwd=root)
    return head + ("-dirty" if dirty else "")
