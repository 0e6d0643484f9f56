"""Checkpoints: orbax save/restore of one seed's whole training state, plus a JSON description.

Layout of a run folder (see registry.py for the rest):

    runs/<run_id>/checkpoints/<iteration:08d>/state/        every leaf of the TrainState (resume)
    runs/<run_id>/checkpoints/<iteration:08d>/policy/       both players' parameters and normalisers
    runs/<run_id>/checkpoints/<iteration:08d>/checksums.json     sha256 of every file of both trees
    runs/<run_id>/checkpoints/<iteration:08d>/description.json

`description.json` is written last (atomically), so a checkpoint folder without it is an
incomplete write and is ignored. Restores check the files against `checksums.json` first: orbax
reads a flipped byte or a cut file without complaint, and would hand back a wrong policy whose
evaluation is then stored as a result. (Checkpoints written before checksums existed have none
and are restored unchecked.) Leaves are stored by their tree path; zero-size arrays (MJX has
some) are skipped, since orbax refuses them, and rebuilt from the template on restore.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np

DESCRIPTION = "description.json"
REMEDY = "to train on from the run's previous checkpoint (if it has one), or retrain the run"
"""What a corrupt-checkpoint message advises after 'remove <the checkpoint>'."""
CHECKSUMS = "checksums.json"
TREES = ("state", "policy")


class CheckpointError(RuntimeError):
    """A checkpoint that is missing or unreadable; the message is one line."""


def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def _named_leaves(tree) -> dict[str, Any]:
    import jax  # here, not at the top: `ls` reads checkpoint folders without paying for jax

    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    out = {}
    for i, (path, leaf) in enumerate(flat):
        name = f"{i:04d}" + "".join(c if c.isalnum() else "_" for c in jax.tree_util.keystr(path))
        out[name] = np.asarray(leaf)
    return out


def _save_tree(path: Path, tree) -> None:
    leaves = {k: v for k, v in _named_leaves(tree).items() if v.size > 0}
    with _checkpointer() as ckptr:
        ckptr.save(path.absolute(), leaves)
        ckptr.wait_until_finished()


_FAILED_RESTORES: set[str] = set()


class _StrayReadFilter:
    """Drops asyncio's "Task exception was never retrieved" reports of reads under a checkpoint
    whose restore already failed. When one leaf's read fails, orbax's gather stops waiting for
    the others; those that fail too (a truncated file fails every leaf) are garbage-collected
    unretrieved, and each would print a traceback after the one-line error. Reports naming any
    other path pass through."""

    def filter(self, record) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        # asyncio says "Task exception ..." or "Future exception was never retrieved".
        if exc is None or "exception was never retrieved" not in record.getMessage():
            return True
        return not _names_a_failed_restore(str(exc))


def _names_a_failed_restore(text: str) -> bool:
    # A failed path must not match a longer name: ".../policy" is not ".../policy2".
    return any(re.search(re.escape(p) + r"(?![\w.-])", text) for p in _FAILED_RESTORES)


def _quiet_stray_reads() -> None:
    """Silence the two kinds of report that stray reads of a failed restore produce.

    Reads still in flight can finish on orbax's closed event loop, and each reports "Event loop
    is closed" (or its own read error) as an unraisable exception; reads that fail after the
    restore gave up are logged by asyncio (see `_StrayReadFilter`). Either is a screen of
    tracebacks after the error the user was already given. Everything else is reported as before."""
    import logging

    asyncio_log = logging.getLogger("asyncio")
    if not any(isinstance(f, _StrayReadFilter) for f in asyncio_log.filters):
        asyncio_log.addFilter(_StrayReadFilter())
    previous = sys.unraisablehook
    if getattr(previous, "_asabench_quiet", False):
        return

    def hook(unraisable):
        text = str(unraisable.exc_value)
        closed_loop = isinstance(unraisable.exc_value, RuntimeError) and "Event loop is closed" in text
        if not (closed_loop or _names_a_failed_restore(text)):
            previous(unraisable)

    hook._asabench_quiet = True
    sys.unraisablehook = hook


def _sha256(f: Path) -> str:
    h = hashlib.sha256()
    with open(f, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _checksums(path: Path) -> dict[str, str]:
    """{path relative to the checkpoint folder: sha256} for every file of its trees."""
    return {f.relative_to(path).as_posix(): _sha256(f)
            for tree in TREES for f in sorted((path / tree).rglob("*")) if f.is_file()}


def _verify(tree_path: Path) -> None:
    """Raise CheckpointError when a file of this tree is missing or differs from its checksum."""
    root = tree_path.parent
    listing = root / CHECKSUMS
    if not listing.is_file():
        return  # written before checksums existed
    try:
        want = json.loads(listing.read_text())
        if not isinstance(want, dict):
            raise ValueError
    except (ValueError, UnicodeDecodeError):  # JSONDecodeError is a ValueError
        raise CheckpointError(f"checkpoint {root} is corrupt ({CHECKSUMS} is not a JSON object); remove {root} {REMEDY}") from None
    prefix = tree_path.name + "/"
    for rel, digest in sorted(want.items()):
        if not rel.startswith(prefix):
            continue
        f = root / rel
        if not f.is_file():
            problem = "is missing"
        elif _sha256(f) != digest:
            problem = "does not match its checksum"
        else:
            continue
        raise CheckpointError(f"checkpoint {tree_path} is corrupt ({rel} {problem}); remove {root} {REMEDY}")


def _restore_tree(path: Path, template):
    """Restore into the structure of `template` (arrays or ShapeDtypeStructs)."""
    import jax

    _verify(Path(path))
    flat, treedef = jax.tree_util.tree_flatten(template)
    names = list(_named_leaves(jax.tree_util.tree_map(lambda x: np.zeros((0,)), template)).keys())
    wanted = {n: jax.ShapeDtypeStruct(np.shape(x), x.dtype) for n, x in zip(names, flat) if np.prod(np.shape(x)) > 0}
    _quiet_stray_reads()  # before the restore: stray reads can finish while it unwinds
    try:
        with _checkpointer() as ckptr:
            got = ckptr.restore(path.absolute(), wanted)
    except Exception as e:  # orbax raises many types; the user needs the path and the reason
        _FAILED_RESTORES.update({str(path.absolute()), os.path.realpath(path)})  # as given, and as resolved
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        reason = reason if len(reason) <= 160 else reason[:160] + "..."
        raise CheckpointError(f"checkpoint {path} is unreadable or does not match this config ({reason}); "
                              f"remove {path.parent} {REMEDY}") from None
    leaves = [np.asarray(got[n]) if n in got else np.zeros(np.shape(x), x.dtype) for n, x in zip(names, flat)]
    for leaf, x in zip(leaves, flat):
        if leaf.shape != tuple(np.shape(x)):
            raise CheckpointError(f"checkpoint {path} has a leaf of shape {leaf.shape}, expected {np.shape(x)}")
    return jax.tree_util.tree_unflatten(treedef, leaves)


def policy_of(state, players=("protagonist", "adversary")) -> dict:
    """The part of a TrainState that a policy needs: params and normalisers of the players.

    An attacker's checkpoint keeps only its adversary: its protagonist is a frozen copy of the
    victim, whose own checkpoint already holds it.
    """
    return {name: {"params": getattr(state, name).params, "stats": getattr(state, name).stats} for name in players}


def policy_players(description: dict) -> tuple[str, ...]:
    return ("adversary",) if description.get("kind") == "attack" else ("protagonist", "adversary")


def save(run_dir: Path, iteration: int, state, description: dict, keep: int = 2) -> Path:
    """Write one seed's state. Older complete checkpoints beyond `keep` are removed."""
    import jax

    root = Path(run_dir) / "checkpoints"
    path = root / f"{iteration:08d}"
    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    state = jax.device_get(state)
    _save_tree(path / "state", state)
    _save_tree(path / "policy", policy_of(state, policy_players(description)))
    (path / CHECKSUMS).write_text(json.dumps(_checksums(path), indent=1, sort_keys=True))
    tmp = path / (DESCRIPTION + ".tmp")
    tmp.write_text(json.dumps(description, indent=2, sort_keys=True))
    os.replace(tmp, path / DESCRIPTION)
    for old in complete_checkpoints(run_dir)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return path


def complete_checkpoints(run_dir: Path) -> list[Path]:
    root = Path(run_dir) / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / DESCRIPTION).is_file())


def latest(run_dir: Path) -> Path | None:
    found = complete_checkpoints(run_dir)
    return found[-1] if found else None


def final_is_missing(run_dir: Path, num_iterations: int) -> bool:
    """Whether a completed run's final checkpoint is gone (removed by hand, or on the advice for a
    corrupt one): the run can then be neither evaluated nor attacked until it is retrained."""
    last = latest(run_dir)
    return last is None or int(last.name) < num_iterations


DESCRIPTION_KEYS = ("config", "obs_size", "action_size")
"""What loading a policy reads from a description.json."""


def read_description(path: Path) -> dict:
    f = Path(path) / DESCRIPTION
    try:
        desc = json.loads(f.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint description at {f}") from None
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise CheckpointError(f"checkpoint description {f} is corrupt (not JSON); remove {f.parent} {REMEDY}") from None
    missing = [k for k in DESCRIPTION_KEYS if not isinstance(desc, dict) or k not in desc]
    if missing:
        raise CheckpointError(f"checkpoint description {f} is incomplete: it lacks {', '.join(missing)}; "
                              f"remove {f.parent} {REMEDY}")
    return desc


def restore_state(path: Path, template):
    return _restore_tree(Path(path) / "state", template)


def restore_policy(path: Path, template: dict):
    return _restore_tree(Path(path) / "policy", template)
