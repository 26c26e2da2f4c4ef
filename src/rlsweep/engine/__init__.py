"""The engines: the fused (compiled) population, the host loop, and their parts.

Importing the package turns on JAX's persistent compilation cache (``compile_cache``), so
that a program compiled once on this machine (a report's, a study's probe, a resumed run's)
loads in a fraction of its compile time in the next process."""

from rlsweep.engine import compile_cache

compile_cache.enable()
