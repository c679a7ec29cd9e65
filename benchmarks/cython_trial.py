"""A trial: the per-result path compiled by Cython as it is, against the tree, alternating.

    .venv/bin/pip install cython            # the trial's compiler (the package's build has its own)
    python benchmarks/cython_trial.py [--rounds 2] [--evaluations 40000]

The committed tree (``git archive HEAD``) is copied to a temporary folder with this tree's built
twins, and the modules of MODULES are compiled there by Cython unchanged (pure-Python mode,
annotations ignored). Then the no-op capacity (benchmarks/capacity_by_build.py's measurement, one and
two worker processes) and a 20-s run of the demo's config (its coordinator's CPU per result) are taken
of the copy and of this tree in turn, each with itself first on ``PYTHONPATH``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# benchmarks/ holds files named like the packages; keep it off the import path
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

ROOT = Path(__file__).resolve().parent.parent


def _measure_code() -> str:
    """benchmarks/capacity_by_build.py's measurement of a tree's no-op capacity."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "capacity_by_build", Path(__file__).parent / "capacity_by_build.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return str(module.MEASURE)


MODULES = [
    "coordinator/engine.py", "coordinator/operators.py", "coordinator/cmaes.py", "coordinator/dispatch.py",
    "coordinator/checks.py", "coordinator/verify.py", "coordinator/quota.py", "coordinator/events.py",
    "coordinator/coordinator.py", "coordinator/listener.py", "farm/wire.py", "farm/genome.py",
    "farm/termination.py", "farm/codec.py", "farm/auth.py", "record/feed.py",
]  # fmt: skip
BUILD = """
import sys
from Cython.Build import cythonize
from setuptools import setup
directives = {"binding": True, "annotation_typing": False}
setup(ext_modules=cythonize(sys.argv[1:], language_level=3, nthreads=2, compiler_directives=directives),
      script_args=["build_ext", "--inplace", "-j", "2"])
"""


def compiled_copy(tmp: Path) -> Path:
    tree = tmp / "compiled"
    tree.mkdir()
    archive = subprocess.run(["git", "archive", "HEAD"], cwd=ROOT, capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    for so in [*ROOT.glob("farm/*.so"), *ROOT.glob("record/*.so")]:
        shutil.copy(so, tree / so.relative_to(ROOT))
    (tree / "pyproject.toml").rename(tree / "pyproject.off")  # setup() would read its project table
    (tree / "setup.py").unlink()
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", BUILD, *MODULES], cwd=tree, check=True, capture_output=True)
    print(f"compiled {len(MODULES)} modules in {time.perf_counter() - t0:.0f} s")
    return tree


def capacity(tree: Path, evaluations: int) -> str:
    done = subprocess.run(
        [sys.executable, "-c", _measure_code(), str(evaluations)],
        cwd=tree, env=os.environ | {"PYTHONPATH": str(tree)},
        capture_output=True, text=True, timeout=300, start_new_session=True,
    )  # fmt: skip
    line = next((x for x in done.stdout.splitlines() if x.startswith("RATES")), "RATES failed failed")
    return ", ".join(line.split()[1:])


def demo_cpu(tree: Path, tmp: Path) -> str:
    config = tmp / "demo20.toml"
    config.write_text(
        re.sub(r"max_wall_time = \d+", "max_wall_time = 20", (ROOT / "configs/demo.toml").read_text())
    )
    out = subprocess.run(
        [sys.executable, "-m", "app", "coordinator", "--config", str(config), "--local-workers", "2",
         "-o", str(tmp / "demo.mcap"), "--overwrite", "-q"],
        cwd=tree, env=os.environ | {"PYTHONPATH": str(tree)}, capture_output=True, text=True, timeout=300,
    ).stdout  # fmt: skip
    found = re.search(r"\((\d+)/s\).*CPU (\d+) µs per result", out)
    return f"{found.group(1)}/s, {found.group(2)} µs" if found else "failed"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--evaluations", type=int, default=40_000)
    args = ap.parse_args()
    try:
        import Cython  # noqa: F401
    except ImportError:
        raise SystemExit("the trial compiles with Cython: .venv/bin/pip install cython") from None
    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        copy = compiled_copy(tmp)
        head = "no-op evaluations/s (1, 2 worker processes) | demo: evaluations/s, coordinator CPU a result"
        print(f"\n| round | build | {head} |")
        print("|---|---|---|---|")
        for k in range(args.rounds):
            for label, tree in (("compiled as is", copy), ("this tree", ROOT)):
                print(
                    f"| {k + 1} | {label} | {capacity(tree, args.evaluations)} | {demo_cpu(tree, tmp)} |",
                    flush=True,
                )


if __name__ == "__main__":
    main()
