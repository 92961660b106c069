"""Where a result came from: the command line that made it and the commit of the code, for every summary written.

Every JSON summary a recipe writes (a run's ``summary.json``, a study's, each recipe's own) carries
``"provenance": provenance()``: the command line (``argv``, its script and every path inside the repository written
relative to the repository root, so that no summary records where a machine keeps its checkout), the full git
commit of the checkout and whether its tree was clean (``git status --porcelain`` empty: an uncommitted change or
an untracked file makes a result that the commit alone does not re-make).  Outside a git checkout (an installed
package, no ``git``) the two git fields are null.

Take it when the command starts, before the outputs are written: a recipe writing into ``results/`` dirties the
tree itself.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["REPO_ROOT", "provenance", "relative_argv", "repo_relative"]

#: the checkout this package runs from (``navrl/experiment/provenance.py`` -> the repository root)
REPO_ROOT = Path(__file__).resolve().parents[2]
_GIT_TIMEOUT_S = 30.0


def _git(root: Path, *args: str) -> str | None:
    """``git -C root <args>``'s output, or None when git is missing, `root` is no checkout, or git fails."""
    try:
        done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=_GIT_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout if done.returncode == 0 else None


def _relative(arg: str, root: Path, script: bool = False) -> str:
    """`arg` relative to `root` when it names a path inside it; the script (``argv[0]``) outside it by its name
    only; another absolute path outside it as ``~/...`` under the home folder, else ``<elsewhere>/<its name>``
    (never an absolute machine path); anything else as given."""
    path = Path(arg)
    if not (path.is_absolute() or script):
        return arg
    full = path if path.is_absolute() else Path.cwd() / path
    try:
        return full.resolve().relative_to(root).as_posix()
    except (ValueError, OSError):
        if not path.is_absolute():
            return arg
        if script:
            return path.name
        try:  # a user's own folder (the wake cache, say) reads the same for every user
            return "~/" + path.relative_to(Path.home()).as_posix()
        except ValueError:  # anywhere else on this machine: only its last part means anything elsewhere
            return f"<elsewhere>/{path.name}"


def repo_relative(path: str | Path, root: Path = REPO_ROOT) -> str:
    """`path` relative to the repository root if it lies inside it (as a summary records it), else as given."""
    return _relative(str(path), Path(root).resolve())


def relative_argv(argv: Sequence[str], root: Path = REPO_ROOT) -> list[str]:
    """`argv` with its script path, and each absolute path inside `root`, relative to `root`."""
    root = Path(root).resolve()
    return [_relative(a, root, script=(i == 0)) for i, a in enumerate(argv)]


def provenance(argv: Sequence[str] | None = None, root: str | Path | None = None, script: str | None = None) -> dict:
    """``{"argv": [...], "git_commit": "<40 hex>" | None, "git_clean": bool | None}`` of this command in the
    checkout `root` (default: the one this package runs from).

    `argv`: the command line, default ``sys.argv``; a recipe's ``main(argv)`` (its arguments without the script, as
    tests call it) passes ``script=__file__`` too, which then comes first: ``provenance(argv, script=__file__)``
    records the same whether the recipe ran from a shell or was called."""
    root = Path(root).resolve() if root is not None else REPO_ROOT
    commit = _git(root, "rev-parse", "--verify", "HEAD")
    status = _git(root, "status", "--porcelain") if commit is not None else None
    full = list(sys.argv) if argv is None else [*([script] if script else []), *argv]
    return {"argv": relative_argv(full, root),
            "git_commit": commit.strip() if commit else None,
            "git_clean": (status.strip() == "") if status is not None else None}
