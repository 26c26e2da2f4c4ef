"""Checkpoints of a fused population between chunks, and exact resume from them.

What is saved is everything the chunk loop carries: every slot's carry (parameters,
targets, Adam moments, replay buffers, environment states, random keys, counters and the
episode log so far), which member each slot holds, the retired members' results, and the
loop's own counters (training time, chunks, the efficiency figures). Chunk boundaries do
not change results, so a population restored from a checkpoint continues exactly as the
uninterrupted one would (tested with real SIGKILLs).

The file is Flax's msgpack serialisation (``flax.serialization.msgpack_serialize``) of a
dict of NumPy arrays, never pickle, written atomically (a temporary file and a rename), so
a kill during the write leaves the previous checkpoint intact. A checkpoint carries a key
(the members' configurations and seeds, ``pad_to``, the backend and this format's version)
and is refused, with a one-line error, where the key does not match.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization

from rlsweep._version import __version__
from rlsweep.config import ConfigError
from rlsweep.engine.distributed import fetch
from rlsweep.storage import atomic_write

FORMAT = 1


class CheckpointError(ConfigError):
    """A checkpoint that cannot be used (another run's, another version's, or damaged)."""


def population_key(configs, seeds, pad_to: int | None) -> str:
    """What a checkpoint must match: the members, their order and the program shape."""
    blob = json.dumps(
        {
            "format": FORMAT,
            "configs": [c.config_hash() for c in configs],
            "seeds": [int(s) for s in seeds],
            "pad_to": pad_to,
            "backend": jax.default_backend(),
        },
        sort_keys=True,
    ).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def leaves_dict(tree) -> dict[str, np.ndarray]:
    return {str(i): np.asarray(x) for i, x in enumerate(fetch(jax.tree.leaves(tree)))}


def tree_from(template, leaves: dict[str, Any], what: str):
    """``template``'s structure with the saved leaves, checked leaf by leaf."""
    ref, treedef = jax.tree.flatten(template)
    if len(leaves) != len(ref):
        raise CheckpointError(
            f"{what}: {len(leaves)} arrays saved, the program has {len(ref)} (saved by "
            "another rlsweep version?); pass --fresh to discard it"
        )
    out = []
    for i, r in enumerate(ref):
        x = np.asarray(leaves[str(i)])
        if x.shape != r.shape or x.dtype != r.dtype:
            raise CheckpointError(
                f"{what}: array {i} is {x.dtype}{list(x.shape)}, the program's "
                f"{r.dtype}{list(r.shape)}; pass --fresh to discard it"
            )
        out.append(x)
    return jax.tree.unflatten(treedef, out)


def save(path: str | Path, key: str, state: dict) -> None:

    blob = {"key": key, "format": FORMAT, "rlsweep": __version__, **state}
    atomic_write(Path(path), serialization.msgpack_serialize(blob))


def load(path: str | Path, key: str) -> dict:
    """The saved state, or ``CheckpointError`` with a one-line reason."""

    try:
        blob = serialization.msgpack_restore(Path(path).read_bytes())
    except Exception as e:  # truncated, corrupted, not msgpack
        raise CheckpointError(
            f"checkpoint {path} is damaged ({type(e).__name__}); pass --fresh to discard it"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has another format ({blob.get('format') if isinstance(blob, dict) else '?'}"
            f", this rlsweep reads {FORMAT}); pass --fresh to discard it"
        )
    if blob.get("key") != key:
        raise CheckpointError(
            f"checkpoint {path} belongs to other members or another program shape; "
            "pass --fresh to discard it"
        )
    return blob
