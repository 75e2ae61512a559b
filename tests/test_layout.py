"""One module name, one thing: no two .py files in the product's packages or the studies tree share a file name.

A name seen twice (three `sources.py`, each for a different thing) sends a reader to the wrong file. The names below
are deliberately parallel: the same role in each package or family, side by side.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = ("kinrt_edge", "export", "firmware_bridge", "studies")
PACKAGE_FILES = {"__init__.py", "__main__.py"}
PARALLEL = {
    # each motor family's own frames, motor protocol, table rules and virtual motor (firmware_bridge/damiao/, robstride/)
    "frames.py": {"firmware_bridge/damiao/frames.py", "firmware_bridge/robstride/frames.py"},
    "protocol.py": {"firmware_bridge/damiao/protocol.py", "firmware_bridge/robstride/protocol.py"},
    "virtual.py": {"firmware_bridge/damiao/virtual.py", "firmware_bridge/robstride/virtual.py"},
    "table_rules.py": {"firmware_bridge/damiao/table_rules.py", "firmware_bridge/robstride/table_rules.py"},
    # each package's own: the edge CLI and the training side's plug-in commands; each package's exception tree
    "cli.py": {"kinrt_edge/cli.py", "export/cli.py"},
    "errors.py": {"kinrt_edge/core/errors.py", "firmware_bridge/errors.py"},
    # `kinrt-edge run`, one module per target
    "run.py": {"kinrt_edge/sim/run.py", "kinrt_edge/robot/run.py"},
}


def modules_by_name(root: Path) -> dict[str, set[str]]:
    found = defaultdict(set)
    for tree in TREES:
        for path in (root / tree).rglob("*.py"):
            if "assets" not in path.relative_to(root).parts and path.name not in PACKAGE_FILES:
                found[path.name].add(path.relative_to(root).as_posix())
    return found


def test_no_module_name_is_used_for_two_things():
    found = modules_by_name(ROOT)
    assert len(found) > 50, f"only {len(found)} module names under {ROOT}"  # a wrong ROOT must not pass vacuously
    shared = {name: sorted(paths) for name, paths in found.items() if len(paths) > 1 and paths != PARALLEL.get(name)}
    assert not shared, "module names used more than once (name each file by what it is):\n" + "\n".join(
        f"  {name}: {', '.join(paths)}" for name, paths in sorted(shared.items())
    )


def test_the_parallel_names_still_exist():
    """An allowed pair that is gone must leave the list too, else the list outlives the code it excuses."""
    found = modules_by_name(ROOT)
    stale = {name: sorted(paths - found.get(name, set())) for name, paths in PARALLEL.items() if paths - found.get(name, set())}
    assert not stale, f"PARALLEL names files that are not there: {stale}"
