"""Process set-up for entry scripts: quiet platform probing and a persistent compilation cache.

Entry scripts (``experiments/*.py``, ``make demo``) call :func:`configure` first thing in
``main``, before anything touches a JAX backend::

    from mvpose_jax import runtime

    def main(argv):
        runtime.configure()
        ...

What it does:

* **Platform probing.** Left to itself, JAX tries every platform it knows when the first
  array is made and logs (at INFO level, which absl scripts print) "Unable to initialize
  backend 'tpu'" on a machine without one. When no accelerator plugin is installed (no
  ``libtpu``, no ``jax_plugins`` package such as the CUDA or ROCm plugins) and the user has
  not chosen platforms (``JAX_PLATFORMS`` / ``jax_platforms``), nothing but the CPU can
  initialise, so the platforms are set to ``cpu`` and the probe does not run. Where a plugin
  is installed nothing is changed, so a GPU or TPU that fails to start is still reported.
* **Persistent compilation cache.** Compiled XLA programs are kept on disk
  (``jax_compilation_cache_dir``), so a second run of a script loads them instead of
  compiling again. The folder is, in order: the ``cache_dir`` argument; the
  ``MVPOSE_JAX_CACHE_DIR`` environment variable (empty, ``0`` or ``off`` turn the cache
  off); JAX's own ``JAX_COMPILATION_CACHE_DIR`` / ``jax_compilation_cache_dir`` when the
  user set it; else ``$XDG_CACHE_HOME/mvpose_jax/jax`` (``~/.cache/mvpose_jax/jax``). Every
  program is cached, however short its compilation: the pipeline compiles many sub-second
  programs whose sum is most of a short run. ``jax_compilation_cache_max_size`` bounds the
  folder if that is wanted.

Library code never calls this: it is the entry script's choice (the library stays free of
global side effects).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import importlib.util
import os
import pkgutil
from pathlib import Path

__all__ = [
    "CACHE_ENV",
    "RuntimeSettings",
    "accelerator_plugins",
    "configure",
    "default_cache_dir",
]

#: environment variable naming the compilation cache folder ("", "0", "off": no cache).
CACHE_ENV = "MVPOSE_JAX_CACHE_DIR"
_OFF = {"", "0", "off", "none", "false"}


@dataclasses.dataclass(frozen=True)
class RuntimeSettings:
    """What :func:`configure` did.

    Attributes:
      platforms: the ``jax_platforms`` value it set ("cpu"), or None when it left it alone.
      cache_dir: the persistent compilation cache folder in use, or None when off.
      reason: one line per decision, for a ``--verbose`` print or a log.
    """

    platforms: str | None
    cache_dir: Path | None
    reason: tuple[str, ...]


def default_cache_dir(environ: dict[str, str] | None = None) -> Path | None:
    """The cache folder from the environment: ``MVPOSE_JAX_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/mvpose_jax/jax``, else ``~/.cache/mvpose_jax/jax``; None when
    ``MVPOSE_JAX_CACHE_DIR`` turns the cache off."""
    env = os.environ if environ is None else environ
    if CACHE_ENV in env:
        value = env[CACHE_ENV].strip()
        return None if value.lower() in _OFF else Path(value).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mvpose_jax" / "jax"


def accelerator_plugins() -> list[str]:
    """Names of the installed JAX accelerator plugins (TPU, CUDA, ROCm, ...), without
    importing them: ``libtpu``, the ``jax_plugins`` namespace packages and the
    ``jax_plugins`` entry points (how JAX itself discovers them)."""
    found = []
    if importlib.util.find_spec("libtpu") is not None:
        found.append("libtpu")
    spec = importlib.util.find_spec("jax_plugins")
    if spec is not None and spec.submodule_search_locations:
        found += [
            f"jax_plugins.{m.name}" for m in pkgutil.iter_modules(spec.submodule_search_locations)
        ]
    try:
        found += [
            f"entry point {ep.name}" for ep in importlib.metadata.entry_points(group="jax_plugins")
        ]
    except Exception:  # noqa: BLE001 - broken metadata must not stop a script
        pass
    return sorted(set(found))


def _backends_initialized() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):
        return False


def configure(
    cache_dir: str | os.PathLike | None = None,
    *,
    quiet_probe: bool = True,
    min_compile_time_secs: float = 0.0,
) -> RuntimeSettings:
    """Sets up JAX for an entry script (see the module docstring).

    Call it before the first array is made; once JAX's backends exist the platform choice
    is left as it is.

    Args:
      cache_dir: the persistent compilation cache folder; None = from the environment
        (:func:`default_cache_dir`, or JAX's own setting when the user made one).
      quiet_probe: restrict JAX to the CPU when no accelerator plugin is installed and the
        user chose no platforms.
      min_compile_time_secs: cache only programs that took at least this long to compile.

    Returns:
      A :class:`RuntimeSettings` saying what was set.
    """
    import jax

    reasons = []
    platforms = None
    if quiet_probe:
        plugins = accelerator_plugins()
        if "JAX_PLATFORMS" in os.environ or jax.config.jax_platforms:
            reasons.append(f"platforms chosen by the user: {jax.config.jax_platforms!r}")
        elif plugins:
            reasons.append(f"accelerator plugins installed ({', '.join(plugins)}): JAX probes them")
        elif _backends_initialized():
            reasons.append("JAX backends already initialised: platforms left as they are")
        else:
            jax.config.update("jax_platforms", "cpu")
            platforms = "cpu"
            reasons.append("no accelerator plugin installed: platforms = cpu (no probing)")

    if cache_dir is not None:
        folder = Path(cache_dir).expanduser()
    elif CACHE_ENV not in os.environ and jax.config.jax_compilation_cache_dir:
        folder = Path(jax.config.jax_compilation_cache_dir)
    else:
        folder = default_cache_dir()
    if folder is None:
        reasons.append(f"compilation cache off ({CACHE_ENV}={os.environ.get(CACHE_ENV)!r})")
    else:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            reasons.append(f"compilation cache off: cannot create {folder} ({err})")
            folder = None
    if folder is not None:
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs", float(min_compile_time_secs)
        )
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        reasons.append(f"compilation cache in {folder}")
    return RuntimeSettings(platforms, folder, tuple(reasons))
