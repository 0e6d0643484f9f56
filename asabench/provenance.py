"""Where a result came from: code version, package versions, device."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("asabench", "jax", "jaxlib", "mujoco", "mujoco-mjx", "playground", "brax", "flax", "optax",
            "orbax-checkpoint", "dm-control", "numpy")


@functools.cache
def code_version() -> str:
    """$ASABENCH_COMMIT when set (a copied tree, e.g. on a GPU machine, may hold no .git or a
    stale one), else `git describe --always --dirty` of the source tree, else the package version."""
    import os

    if os.environ.get("ASABENCH_COMMIT"):
        return os.environ["ASABENCH_COMMIT"]
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=10"], cwd=here,
                             capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return "v" + package_versions().get("asabench", "unknown")


@functools.cache
def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def device_description() -> str:
    import jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}:{kind} x{jax.device_count()}"
