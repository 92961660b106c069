"""`navrl.experiment.provenance`: the command line relative to the repository root, the commit and whether the tree
was clean, in a real temporary git checkout (clean, then dirty) and outside any checkout."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from navrl.experiment.provenance import REPO_ROOT, provenance, relative_argv

GIT_ENV = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
           "GIT_COMMITTER_EMAIL": "t@t", "GIT_CONFIG_GLOBAL": "/dev/null", "GIT_CONFIG_SYSTEM": "/dev/null"}


def _git(repo: Path, *args: str) -> str:
    import os

    done = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, check=True,
                          env={**os.environ, **GIT_ENV})
    return done.stdout.strip()


@pytest.fixture
def repo(tmp_path) -> Path:
    root = tmp_path / "checkout"
    (root / "recipes").mkdir(parents=True)
    (root / "recipes" / "x.py").write_text("print('x')\n")
    _git(root, "init", "-q")
    _git(root, "add", ".")
    _git(root, "commit", "-q", "-m", "first")
    return root


def test_a_clean_then_dirty_checkout(repo):
    head = _git(repo, "rev-parse", "HEAD")
    argv = [str(repo / "recipes" / "x.py"), "--out", str(repo / "results" / "a"), "--episodes", "3", "/elsewhere/f"]
    clean = provenance(argv, root=repo)
    assert clean == {"argv": ["recipes/x.py", "--out", "results/a", "--episodes", "3", "<elsewhere>/f"],
                     "git_commit": head, "git_clean": True}
    assert len(clean["git_commit"]) == 40
    (repo / "recipes" / "x.py").write_text("print('changed')\n")
    assert provenance(argv, root=repo)["git_clean"] is False
    _git(repo, "checkout", "--", "recipes/x.py")
    (repo / "new_file.txt").write_text("untracked\n")  # an untracked file is a change the commit does not hold
    assert provenance(argv, root=repo)["git_clean"] is False


def test_outside_a_checkout_the_git_fields_are_null(tmp_path):
    got = provenance([str(tmp_path / "script.py"), "--flag"], root=tmp_path)
    assert got == {"argv": ["script.py", "--flag"], "git_commit": None, "git_clean": None}


def test_the_script_is_never_an_absolute_machine_path(monkeypatch, tmp_path):
    monkeypatch.chdir(REPO_ROOT)
    assert relative_argv(["recipes/reproduce.py", "--task", "published"]) == ["recipes/reproduce.py", "--task",
                                                                              "published"]
    assert relative_argv([str(REPO_ROOT / "recipes" / "evaluate.py")]) == ["recipes/evaluate.py"]
    assert relative_argv(["/usr/lib/python3/site-packages/pytest/__main__.py", "-q"]) == ["__main__.py", "-q"]
    # other absolute paths outside the checkout: home-relative, else only their name
    assert relative_argv(["x.py", str(Path.home() / ".cache" / "w"), "/mnt/data/runs"]) == [
        "x.py", "~/.cache/w", "<elsewhere>/runs"]
    monkeypatch.chdir(tmp_path)  # a relative script seen from elsewhere stays as typed
    assert relative_argv(["recipes/reproduce.py"]) == ["recipes/reproduce.py"]


def test_this_checkout_records_its_own_commit():
    got = provenance(["recipes/train_velocity.py"])
    if got["git_commit"] is None:
        pytest.skip("not run from a git checkout")
    assert got["git_commit"] == _git(REPO_ROOT, "rev-parse", "HEAD") and isinstance(got["git_clean"], bool)


def test_a_recipe_records_the_same_from_a_shell_or_called_with_its_arguments(monkeypatch):
    script = str(REPO_ROOT / "recipes" / "evaluate.py")
    called = provenance(["--episodes", "3"], script=script)["argv"]
    monkeypatch.setattr("sys.argv", [script, "--episodes", "3"])  # from a shell: sys.argv, the script first
    assert called == provenance(None, script=script)["argv"] == ["recipes/evaluate.py", "--episodes", "3"]
