import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from rlsweep import compile_cache  # noqa: E402

compile_cache.enable()  # populations built by the tests load their programs from disk too

import pytest  # noqa: E402


@pytest.fixture
def engine(monkeypatch):
    """Set the engine's layout options for one test: ``engine(unroll=False)`` trains the
    vmapped programs, as on a GPU (``rlsweep.engine.options.EngineOptions``)."""
    from rlsweep.engine import options

    def use(**changes):
        monkeypatch.setattr(options, "_current", options.EngineOptions(**changes))

    return use
