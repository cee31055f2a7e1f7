"""benchmarks/compare_revisions.py without the trainings (they take hours): the old revision is
checked out into its own worktree (reused, replaced when another commit is asked for), the sides
and their commits reach the JSON, and the aggregate helper's mean / spread skip missing values."""

from __future__ import annotations

import importlib.util
import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("compare_revisions", ROOT / "benchmarks" / "compare_revisions.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _git(*args):
    return subprocess.run(["git", *args], cwd=ROOT, check=True, capture_output=True, text=True).stdout.strip()


@pytest.fixture()
def cr():
    try:
        _git("rev-parse", "HEAD~1")
    except (subprocess.CalledProcessError, FileNotFoundError):
        pytest.skip("needs a git checkout with history")
    return _load()


def test_summary_mean_and_spread_skip_missing(cr):
    assert cr.summary([1.0, 3.0, None]) == {"mean": 2.0, "spread": 2.0, "n": 2}
    assert cr.summary([None]) == {"mean": None, "spread": None, "n": 0}


def test_sides_are_worktrees_of_the_asked_commits(cr, tmp_path, capsys):
    work, out = tmp_path / "work", tmp_path / "cmp.json"
    head, prev = _git("rev-parse", "HEAD"), _git("rev-parse", "HEAD~1")
    try:
        assert cr.main(["HEAD~1", str(tmp_path), "--no-train", "--work", str(work), "--out", str(out)]) == 0
        code = work / "old" / "code"
        assert _git("-C", str(code), "rev-parse", "HEAD") == prev
        assert (code / "dpges" / "__init__.py").exists()
        doc = json.loads(out.read_text())
        assert doc["sides"]["old"] == {"rev": "HEAD~1", "commit": prev}
        assert doc["sides"]["new"]["commit"].startswith(head) and doc["runs"] == {"old": [], "new": []}
        # asking for another commit replaces the worktree instead of silently reusing it
        assert cr.main(["HEAD", str(tmp_path), "--no-train", "--work", str(work), "--out", str(out)]) == 0
        assert _git("-C", str(code), "rev-parse", "HEAD") == head
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(work / "old" / "code")], cwd=ROOT,
                       capture_output=True)
