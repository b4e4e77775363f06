"""benchmarks.against_revision: the child's contract with bench_pipeline, and its errors."""

import ast
import pathlib
import shutil
import subprocess

import pytest

from benchmarks import against_revision, bench_pipeline


def test_child_uses_only_what_bench_pipeline_has():
    tree = ast.parse(against_revision.CHILD)
    used = {
        n.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "B"
    }
    assert used == {"_render", "_models", "_views_of", "_timed", "REPO"}
    assert all(hasattr(bench_pipeline, name) for name in used)


def test_a_checkout_that_cannot_run_the_child_is_named(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(against_revision.CHILD)
    empty = tmp_path / "not_a_checkout"
    empty.mkdir()
    with pytest.raises(RuntimeError, match="not_a_checkout.*exit 1"):
        against_revision._time_checkout(empty, script, 1)


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_an_unknown_revision_is_refused_before_any_timing(tmp_path):
    with pytest.raises(subprocess.CalledProcessError):
        against_revision.main("no-such-revision-xyz", 1, 1, tmp_path)
    assert not list(pathlib.Path(tmp_path).glob("against_*.json"))
