"""One population over the devices of many processes (``jax.distributed``).

Every process runs the same host loop and calls the same compiled programs, each on its
own devices' members (JAX's multi-controller model): the member mesh spans every
process's devices (``population.member_mesh``), and what the host reads between chunks
(the logs, the members still active, a checkpoint's state, the final parameters) is
gathered from every process with ``fetch``, a collective that every process calls at the
same point, and the decisions taken between chunks (the next budget, a stop, a
checkpoint) are taken alike by all (``agree``). Only the first process writes files (``is_main``): the run folder, the
checkpoints, the progress bar, TensorBoard and W&B.
"""

from __future__ import annotations

import jax
import numpy as np

from rlsweep.config import ConfigError


def initialize(
    coordinator: str | None = None, processes: int | None = None, process_id: int | None = None
) -> None:
    """Join the processes of one population (before anything else uses JAX): with no
    arguments JAX finds them on SLURM and Open MPI; otherwise the first process's
    ``HOST:PORT`` and every process's count and index. On a CPU the collectives go
    through Gloo."""
    given = [x is not None for x in (coordinator, processes, process_id)]
    if any(given) and not all(given):
        raise ConfigError("--coordinator, --processes and --process-id go together")
    if processes is not None and not 0 <= process_id < processes:
        raise ConfigError(f"--process-id {process_id} is out of range for --processes {processes}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(coordinator, processes, process_id)
    except (RuntimeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if coordinator is None:
            raise ConfigError(
                f"--distributed: JAX found no SLURM or Open MPI job to join ({msg}); give "
                "--coordinator HOST:PORT --processes N --process-id I instead"
            ) from None
        raise ConfigError(f"jax.distributed.initialize: {msg}") from None


def processes() -> int:
    return jax.process_count()


def is_main() -> bool:
    """Whether this process writes files: the only one, or the first of several."""
    return jax.process_index() == 0


def fetch(tree):
    """The host's copy of ``tree`` (NumPy leaves): ``jax.device_get``, and for the leaves
    that span other processes' devices their whole value, gathered from every process
    (``multihost_utils.process_allgather``; a collective)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    leaves, treedef = jax.tree.flatten(tree)
    spans = [isinstance(x, jax.Array) and not x.is_fully_addressable for x in leaves]
    gathered = iter(
        multihost_utils.process_allgather([x for x, s in zip(leaves, spans) if s], tiled=True)
    )
    out = [np.asarray(next(gathered)) if s else jax.device_get(x) for x, s in zip(leaves, spans)]
    return jax.tree.unflatten(treedef, out)


def agree(budget: int, stop: bool, save: bool) -> tuple[int, bool, bool]:
    """The decisions every process takes between chunks, taken alike by all (a
    collective): the next chunk's budget as the first process timed it, and a stop or a
    checkpoint wherever any process wants one (a signal, its own clock). The processes
    call one program together, so they must call it with the same budget and stop at the
    same chunk."""
    if jax.process_count() == 1:
        return budget, stop, save
    from jax.experimental import multihost_utils

    got = np.asarray(multihost_utils.process_allgather(np.array([budget, stop, save], np.int64)))
    return int(got[0, 0]), bool(got[:, 1].any()), bool(got[:, 2].any())
