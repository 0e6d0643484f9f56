"""Where a result came from: code version, package versions, device."""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGES = ("asabench", "jax", "jaxlib", "mujoco", "mujoco-mjx", "playground", "brax", "flax", "optax",
            "orbax-checkpoint", "dm-control", "numpy")


# What produces results. Edits elsewhere (READMEs, the shipped reports themselves) do not make a
# result's code "-dirty": a report regenerated into a tracked folder would otherwise mark itself.
CODE_PATHS = ("asabench", "tools", "suites", "pyproject.toml")


@functools.cache
def code_version() -> str:
    """$ASABENCH_COMMIT when set (a copied tree, e.g. on a GPU machine, may hold no .git or a
    stale one), else the commit (`git describe --always`) with "-dirty" when CODE_PATHS hold
    uncommitted changes or new files, else the package version."""
    import os

    if os.environ.get("ASABENCH_COMMIT"):
        return os.environ["ASABENCH_COMMIT"]
    return git_version(Path(__file__).resolve().parent.parent) or "v" + package_versions().get("asabench", "unknown")


def git_version(root: Path) -> str | None:
    """The commit of the checkout at `root`, "-dirty" when CODE_PATHS differ from it; None without git."""
    git = lambda *a: subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, timeout=10)  # noqa: E731
    try:
        out = git("describe", "--always", "--abbrev=10")
        if out.returncode != 0 or not out.stdout.strip():
            return None
        changed = git("status", "--porcelain", "--", *CODE_PATHS)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() + ("-dirty" if changed.returncode != 0 or changed.stdout.strip() else "")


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
