"""The house, measured: where ``volatility/`` branches on the kind of run, and how big it is.

    python benchmarks/house.py                 # this tree
    python benchmarks/house.py --tree /tmp/old # another (e.g. a git worktree of an old commit)

A *kind test* is a place in the code of ``volatility/`` that decides by the kind of a run rather
than asking the run's decision space, task or algorithm spec: found from the syntax tree (not by
grep, so docstrings and comments do not count), they are

- a comparison (``==``, ``!=``, ``in``, ``not in``) with a kind's name as a string constant: a
  task id (``swingup``, ``swingup-pixels``, ``gym-discrete``, ``gym-box``), an algorithm
  (``ddpg``, ``crowdq``, ``crowddqn``, ``sb3-*``), an action-space or model kind (``box``,
  ``discrete``, ``continuous``, ``mlp``, ``cnn``, ``ddpg``, ``actor-critics``);
- a use of ``is_continuous`` or ``is_ddpg``;
- ``hasattr(..., "policy_values")`` (asking a model what it is by its methods);
- ``isinstance(..., Discrete | Box)``: a space asked what it is instead of what it does.

Prints a table (kind tests per file, lines of ``volatility/``) and writes
``benchmarks/results/house.json``.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
KIND_NAMES = {"swingup", "swingup-pixels", "gym-discrete", "gym-box", "ddpg", "crowdq",
              "crowddqn", "box", "discrete", "continuous", "mlp", "cnn", "actor-critics",
              "sb3-dqn", "sb3-sac", "sb3-td3", "sb3-ddpg"}
KIND_ATTRIBUTES = {"is_continuous", "is_ddpg"}
SPACE_CLASSES = {"Discrete", "Box"}
BOX_FILES = ("volatility/stats/continuous_analysis.py", "volatility/stats/continuous.py",
             "volatility/report/continuous.py")


def _is_kind_constant(node: ast.AST) -> bool:
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value.lower() in KIND_NAMES
    if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
        return any(_is_kind_constant(e) for e in node.elts)
    return False


def kind_tests(source: str) -> list[tuple[int, str]]:
    """(line, what) of every kind test in one module's source."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            if any(_is_kind_constant(s) for s in sides):
                found.append((node.lineno, "compares with a kind's name"))
        elif isinstance(node, ast.Attribute) and node.attr in KIND_ATTRIBUTES:
            found.append((node.lineno, node.attr))
        elif isinstance(node, ast.Name) and node.id in KIND_ATTRIBUTES:
            found.append((node.lineno, node.id))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            args = node.args
            if (node.func.id == "hasattr" and len(args) == 2
                    and isinstance(args[1], ast.Constant) and args[1].value == "policy_values"):
                found.append((node.lineno, "hasattr policy_values"))
            if node.func.id == "isinstance" and len(args) == 2:
                names = {n.id for n in ast.walk(args[1]) if isinstance(n, ast.Name)}
                if names & SPACE_CLASSES:
                    found.append((node.lineno, "isinstance of a space"))
    # a name imported or defined (def is_ddpg) is not a test; keep the places that decide
    return sorted(set(found))


def measure(tree: Path) -> dict:
    """Kind tests and line counts of ``tree/volatility``."""
    files = sorted((tree / "volatility").rglob("*.py"))
    per_file: dict[str, list] = {}
    lines = 0
    for path in files:
        text = path.read_text()
        lines += len(text.splitlines())
        tests = kind_tests(text)
        if tests:
            per_file[str(path.relative_to(tree))] = tests
    return {"tree": str(tree), "volatility_lines": lines, "modules": len(files),
            "kind_tests": sum(len(v) for v in per_file.values()), "per_file": per_file,
            "box_pipeline_files": [f for f in BOX_FILES if (tree / f).exists()]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, default=HERE, help="the source tree (default this)")
    parser.add_argument("--json", type=Path, default=HERE / "benchmarks/results/house.json")
    args = parser.parse_args()
    if not (args.tree / "volatility").is_dir():
        print(f"house: error: {args.tree} has no volatility/ folder", file=sys.stderr)
        return 2
    result = measure(args.tree)
    print(f"{'file':<48} kind tests (lines)")
    for name, tests in result["per_file"].items():
        print(f"{name:<48} {len(tests):>3}  {', '.join(str(line) for line, _ in tests)}")
    print(f"\nkind tests in volatility/: {result['kind_tests']}")
    print(f"lines of volatility/: {result['volatility_lines']} in {result['modules']} modules")
    print(f"box-only pipeline files left: {', '.join(result['box_pipeline_files']) or 'none'}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
