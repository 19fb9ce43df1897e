"""``solver.yamlio`` composes with libyaml where PyYAML has it and falls back to the pure-Python
composer for anything short of a clean parse inside the bounds. The two must read every file to
the same values at the same lines and columns, and libyaml must accept nothing the Python
composer refuses: those files go to the Python composer, which says why."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from cell.cli import main
from solver import yamlio
from solver.errors import InputError

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "plans").rglob("*.yaml"))

pytestmark = pytest.mark.skipif(not hasattr(yaml, "CSafeLoader"), reason="PyYAML built without libyaml")


def _walked(path: Path, node: yaml.Node | None) -> tuple[object, dict]:
    walk = yamlio._Walk(path)
    return (walk.value(node, (), 1) if node is not None else None), walk.positions


def _same_both_ways(path: Path, text: str) -> None:
    fast = yamlio._compose_in_c(text)
    assert fast is not yamlio._REFUSED, f"{path}: libyaml did not read it"
    assert _walked(path, fast) == _walked(path, yamlio._compose_in_python(path, text))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: str(p.relative_to(REPO)))
def test_every_shipped_file_reads_the_same_with_libyaml(path: Path) -> None:
    _same_both_ways(path, path.read_text())


def test_a_calibration_with_its_residual_reads_the_same_with_libyaml(tmp_path: Path) -> None:
    robot = REPO / "plans" / "robots" / "ur5.yaml"
    assert main(["simulate", str(robot), "--out", str(tmp_path), "--poses", "60", "--seed", "2"]) == 0
    assert main(["solve", "--method", "sum", "--model", "geometric+residual", str(tmp_path)]) == 0
    path = tmp_path / "calibration.yaml"
    _same_both_ways(path, path.read_text())


@pytest.mark.parametrize("text", [
    "a: 1\nb: [1, 2\n",                                   # a syntax error
    "a: 1\na: 2\n",                                       # read by both; the walk refuses the repeat
    "a: \x07\n",                                          # a control character (PyYAML's reader refuses)
    "a: " + "[" * (yamlio.MAX_DEPTH - 2) + "1" + "]" * (yamlio.MAX_DEPTH - 2) + "\n",   # at the depth bound
    "a: " + "[" * yamlio.MAX_DEPTH + "1" + "]" * yamlio.MAX_DEPTH + "\n",             # beyond it
    "a: &x [1, 2]\nb: [" + ", ".join(["*x"] * (yamlio.MAX_NODES // 2)) + "]\n",        # aliases near the node bound
], ids=["syntax error", "repeated key", "control character", "at the depth bound", "beyond the depth bound",
        "many aliases"])
def test_what_libyaml_does_not_read_cleanly_gets_the_python_composers_answer(text: str, tmp_path: Path) -> None:
    path = tmp_path / "f.yaml"
    try:
        yamlio._compose_in_python(path, text)
    except InputError:
        assert yamlio._compose_in_c(text) is yamlio._REFUSED, "libyaml accepted a file the Python composer refuses"

    def answer(compose) -> object:
        try:
            return _walked(path, compose(path, text))
        except InputError as err:
            return str(err)
    assert answer(yamlio._compose) == answer(yamlio._compose_in_python)
