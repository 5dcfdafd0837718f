"""Imports run one way only, mpf_outer <- sitl <- fleet (DESIGN.md): the node that goes on a
companion computer loads nothing of the simulator, and the simulator nothing of the fleet tools."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMPORT = re.compile(r"^\s*(from|import)\s+(\w+)", re.M)


def _imported_packages(package: str) -> dict:
    """top-level package -> the files of ``package`` that import it (at any indentation: lazy ones too)."""
    found: dict = {}
    for f in sorted((ROOT / package).rglob("*.py")):
        for _, name in IMPORT.findall(f.read_text()):
            found.setdefault(name, set()).add(f.relative_to(ROOT).as_posix())
    return found


def test_mpf_outer_imports_neither_sitl_nor_fleet():
    got = _imported_packages("mpf_outer")
    assert "sitl" not in got and "fleet" not in got, {k: got.get(k) for k in ("sitl", "fleet")}


def test_sitl_imports_nothing_of_fleet():
    got = _imported_packages("sitl")
    assert "fleet" not in got, got.get("fleet")


def test_a_node_built_from_a_fleet_file_loads_no_simulator_module():
    code = ("import sys\n"
            "import mpf_outer.run\n"
            "from mpf_outer import fleetfile\n"
            "fleet = fleetfile.load_fleet_nodes('paper-dob3')\n"
            "node = fleetfile.node_for(fleet, 2, auto_engage=True)\n"
            "assert node.config.neighbours == (1, 3), node.config\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('sitl', 'fleet')))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def _functions(package: str):
    """(where, name, lines) of every function and method of ``package``."""
    import ast
    for f in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                yield f"{f.relative_to(ROOT).as_posix()}:{node.lineno}", node, node.end_lineno - node.lineno + 1


def test_no_function_is_over_80_lines_and_the_node_core_stays_small():
    """The house rule the architecture review set (issue 14): a function longer than a screen is
    doing more than one job; NodeCore is the node's state machine over named parts."""
    import ast
    long = [(where, node.name, n) for package in ("mpf_outer", "sitl", "fleet")
            for where, node, n in _functions(package) if not isinstance(node, ast.ClassDef) and n > 80]
    assert long == []
    core, = [n for where, node, n in _functions("mpf_outer") if isinstance(node, ast.ClassDef)
             and node.name == "NodeCore"]
    assert core < 250
