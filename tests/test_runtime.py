"""runtime.configure: CPU-only platforms without a probe where no accelerator plugin exists,
the user's choices respected, and a persistent compilation cache that a second process hits."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mvpose_jax import runtime

REPO = Path(__file__).resolve().parents[1]

# Runs in a fresh interpreter: configure (or not), compile one program, report what happened.
_CHILD = r"""
import json, logging, sys
logging.basicConfig(level=logging.INFO)  # what absl's app.run does: INFO lines are printed
import jax
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
settings = None
if sys.argv[1] == "configure":
    from mvpose_jax import runtime
    s = runtime.configure()
    settings = {"platforms": s.platforms, "cache_dir": str(s.cache_dir) if s.cache_dir else None}
import jax.numpy as jnp
x = jax.jit(lambda a: jnp.cumsum(jnp.sin(a) * 3.0))(jnp.arange(7.0))
x.block_until_ready()
print(json.dumps({
    "settings": settings,
    "platform": jax.devices()[0].platform,
    "jax_platforms": jax.config.jax_platforms,
    "hits": events.count("/jax/compilation_cache/cache_hits"),
    "misses": events.count("/jax/compilation_cache/cache_misses"),
}))
"""


def _run(mode: str, **env) -> tuple[dict, str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "MVPOSE_JAX_"))}
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, mode],
        env=base | env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def test_default_cache_dir_from_the_environment(tmp_path):
    assert runtime.default_cache_dir({}) == Path(
        os.path.expanduser("~"), ".cache", "mvpose_jax", "jax"
    )
    assert runtime.default_cache_dir({"XDG_CACHE_HOME": "/x"}) == Path("/x/mvpose_jax/jax")
    env = {"XDG_CACHE_HOME": "/x", runtime.CACHE_ENV: str(tmp_path / "c")}
    assert runtime.default_cache_dir(env) == tmp_path / "c"
    for off in ("", "0", "off", "OFF"):
        assert runtime.default_cache_dir({runtime.CACHE_ENV: off}) is None


def test_configure_quiet_on_cpu_and_second_process_hits_the_cache(tmp_path):
    cache = tmp_path / "cache"
    plain, log = _run("plain", MVPOSE_JAX_CACHE_DIR=str(cache))
    assert plain["hits"] == 0 and not cache.exists()  # nothing without configure
    first, log1 = _run("configure", MVPOSE_JAX_CACHE_DIR=str(cache))
    assert first["settings"]["cache_dir"] == str(cache)
    assert first["misses"] >= 1 and first["hits"] == 0 and any(cache.iterdir())
    second, _ = _run("configure", MVPOSE_JAX_CACHE_DIR=str(cache))
    assert second["hits"] >= 1 and second["misses"] == 0  # compiled nothing
    assert first["platform"] == second["platform"]
    if runtime.accelerator_plugins():
        pytest.skip("an accelerator plugin is installed: JAX's probing is left alone here")
    assert first["settings"]["platforms"] == "cpu" == first["jax_platforms"]
    assert "Unable to initialize backend" in log  # the probe's INFO line without configure...
    assert "Unable to initialize backend" not in log1  # ...and none with it


def test_configure_respects_the_users_choices(tmp_path):
    out, _ = _run("configure", JAX_PLATFORMS="cpu", MVPOSE_JAX_CACHE_DIR="off")
    assert out["settings"] == {"platforms": None, "cache_dir": None}
    assert out["jax_platforms"] == "cpu" and out["hits"] == out["misses"] == 0
    theirs = tmp_path / "theirs"
    out, _ = _run("configure", JAX_COMPILATION_CACHE_DIR=str(theirs))
    assert out["settings"]["cache_dir"] == str(theirs) and any(theirs.iterdir())
