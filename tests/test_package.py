"""The package's surface: its version matches pyproject.toml, every subpackage lists its
public names in ``__all__`` and they all exist."""

import importlib
import pathlib
import re

import pytest

import mvpose_jax

REPO = pathlib.Path(__file__).resolve().parents[1]
SUBPACKAGES = ["ops", "data", "detector", "pictorial", "prior", "multiview", "pipeline", "evaluate"]


def test_version_matches_pyproject():
    text = (REPO / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', text, re.MULTILINE).group(1)
    assert mvpose_jax.__version__ == version


@pytest.mark.parametrize("name", SUBPACKAGES)
def test_subpackage_all_names_exist(name):
    mod = importlib.import_module(f"mvpose_jax.{name}")
    assert mod.__all__ and len(set(mod.__all__)) == len(mod.__all__)
    for attr in mod.__all__:
        assert hasattr(mod, attr), f"mvpose_jax.{name}.__all__ names missing {attr!r}"
    # a re-exported name equal to a submodule's would hide the submodule from
    # ``from mvpose_jax.<name> import <submodule>``
    submodules = {p.stem for p in (REPO / "mvpose_jax" / name).glob("*.py")}
    submodules |= {p.name for p in (REPO / "mvpose_jax" / name).iterdir() if p.is_dir()}
    assert not submodules & set(mod.__all__)


def _imports(path: pathlib.Path) -> set[str]:
    """The modules a file imports (absolute names; ``from a import b`` gives a and a.b)."""
    import ast

    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def test_the_library_never_imports_configs_or_experiments():
    for path in (REPO / "mvpose_jax").rglob("*.py"):
        bad = {m for m in _imports(path) if m.split(".")[0] in ("configs", "experiments")}
        assert not bad, f"{path.relative_to(REPO)} imports {sorted(bad)}"


def test_no_experiment_script_imports_another():
    scripts = {
        f"experiments.{p.stem}"
        for p in (REPO / "experiments").glob("*.py")
        if 'if __name__ == "__main__"' in p.read_text()
    }
    assert "experiments.multiview" in scripts and "experiments.cli" not in scripts
    for path in (REPO / "experiments").glob("*.py"):
        bad = (_imports(path) & scripts) - {f"experiments.{path.stem}"}
        assert not bad, f"{path.relative_to(REPO)} imports the scripts {sorted(bad)}"
