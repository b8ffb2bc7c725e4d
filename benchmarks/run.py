"""Run the benchmarks: ``python benchmarks/run.py [names]``.

Discovers ``benchmarks/bench_*.py`` modules, each exposing ``main()``, and runs the named ones
(``models`` or ``bench_models``; all when none are named) one after the other, printing a header
per benchmark and a summary of which ones failed. Exit status 1 when any failed.
"""

from __future__ import annotations

import importlib.util
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def discover() -> dict[str, Path]:
    """name (without the bench_ prefix) -> module path."""
    return {p.stem.removeprefix("bench_"): p for p in sorted(HERE.glob("bench_*.py"))}


def run_one(name: str, path: Path) -> bool:
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    if spec is None or spec.loader is None:
        print(f"cannot load {path}")
        return False
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    main = getattr(module, "main", None)
    if main is None:
        print(f"{path.name} has no main()")
        return False
    argv, sys.argv = sys.argv, [str(path)]  # benchmarks parse their own flags: give them none
    try:
        result = main()
    finally:
        sys.argv = argv
    return result is None or result == 0 or not isinstance(result, int)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    found = discover()
    names = [a.removeprefix("bench_").removesuffix(".py") for a in args] or list(found)
    unknown = [n for n in names if n not in found]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)}; available: {', '.join(found)}")
        return 2
    failed = []
    for name in names:
        print(f"=== benchmark {name} ===", flush=True)
        started = time.perf_counter()
        try:
            ok = run_one(name, found[name])
        except Exception:  # a failing benchmark must not stop the others
            traceback.print_exc()
            ok = False
        elapsed = time.perf_counter() - started
        print(f"=== {name}: {'ok' if ok else 'FAILED'} in {elapsed:.1f} s ===", flush=True)
        if not ok:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
