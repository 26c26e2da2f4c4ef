"""Where the test suite's compile time goes: XLA's compiles in every test process, by test,
by test file and by jitted function.

    python benchmarks/suite_compiles.py [--save ROWS.json] [PYTEST ARGS ...]
                                        (default: the suite as make test)

Runs pytest with a ``sitecustomize`` module on ``PYTHONPATH`` that registers a
``jax.monitoring`` listener in every Python process the tests start (pytest's workers and
the command-line subprocesses alike) and, at exit, appends each backend compile (its
seconds, the jitted function's name, the test it ran under: ``PYTEST_CURRENT_TEST``),
each lowering and each load from the persistent cache to a file. Then prints the totals
and the largest rows. Set ``RLSWEEP_COMPILE_CACHE`` to a new folder for a cold run. The
seconds are wall seconds of each compile, so compiles that ran side by side (two
workers, a compile beside an init) add up to more than the suite's wall time.
``--save`` writes every row (test, kind, function, seconds) to a JSON file as well.
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

SITE = r"""
import atexit, json, os
_out = os.environ.get("RLSWEEP_COMPILES_OUT")
if _out:
    _rows = []
    _events = {"backend_compile_duration": "compile", "jaxpr_to_mlir_module_duration": "lower",
               "cache_retrieval_time_sec": "load"}

    def _listen(event, seconds, **kw):
        kind = _events.get(event.rsplit("/", 1)[-1])
        if kind:
            test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" (")[0]
            _rows.append((test, kind, kw.get("fun_name", "?"), seconds))

    try:
        import jax._src.monitoring as _m
        _m.register_event_duration_secs_listener(_listen)
    except Exception:
        pass

    def _dump():
        if _rows:
            with open(os.path.join(_out, f"{os.getpid()}.jsonl"), "a") as f:
                f.writelines(json.dumps(r) + "\n" for r in _rows)

    atexit.register(_dump)
"""

DEFAULT = ["-q", "-n", "2", "--dist", "loadgroup", "-p", "no:cacheprovider"]


def main() -> None:
    args = sys.argv[1:]
    save = None
    if args[:1] == ["--save"]:
        save, args = Path(args[1]), args[2:]
    args = args or DEFAULT
    with tempfile.TemporaryDirectory() as tmp:
        site, out = Path(tmp) / "site", Path(tmp) / "out"
        site.mkdir()
        out.mkdir()
        (site / "sitecustomize.py").write_text(SITE)
        path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH", "")) if p)
        env = dict(os.environ, PYTHONPATH=path, RLSWEEP_COMPILES_OUT=str(out))
        rc = subprocess.call([sys.executable, "-m", "pytest", *args], env=env)
        rows = [json.loads(line) for f in out.glob("*.jsonl") for line in f.open()]
    if save:
        save.write_text(json.dumps(rows))
    totals: collections.Counter = collections.Counter()
    by: dict[str, collections.Counter] = {k: collections.Counter() for k in ("test", "file", "fun")}
    counts: collections.Counter = collections.Counter()
    for test, kind, fun, seconds in rows:
        totals[kind] += seconds
        if kind == "compile":
            by["test"][test] += seconds
            by["file"][test.split("::")[0]] += seconds
            by["fun"][fun] += seconds
            counts[fun] += 1
    print(f"\nbackend compiles {totals['compile']:.0f} s, lowerings {totals['lower']:.0f} s, "
          f"loads from the persistent cache {totals['load']:.0f} s (pytest exit {rc})")  # fmt: skip
    for name, n in (("file", 20), ("test", 40), ("fun", 15)):
        print(f"\nby {name}:")
        for key, seconds in by[name].most_common(n):
            extra = f" ({counts[key]} compiles)" if name == "fun" else ""
            print(f"{seconds:8.1f} s  {key}{extra}")
    sys.exit(rc)


if __name__ == "__main__":
    main()
