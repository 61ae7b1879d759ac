"""Each example in examples/ runs on a tiny sequence, through the public API only."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import kittishape

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.py"))


def _run(example: Path, *args) -> str:
    p = subprocess.run([sys.executable, str(example), *map(str, args)], capture_output=True,
                       text=True, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    return p.stdout


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda p: p.stem)
def test_examples_use_the_public_api_only(example):
    tree = ast.parse(example.read_text(encoding="utf-8"))
    used = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)
            and isinstance(n.value, ast.Name) and n.value.id == "ks"}
    deep = [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
            and (n.module or "").startswith("kittishape")]
    assert deep == [] and used and used <= set(kittishape.__all__), used - set(kittishape.__all__)


@pytest.mark.slow
def test_complete_sequence_example(tiny_root, tmp_path):
    out = _run(EXAMPLES[0], tiny_root, 3, "gt", "--out", tmp_path)
    assert EXAMPLES[0].stem == "complete_sequence"
    assert out.count("CD x1e4 between consecutive outputs") == 2  # temporal, accumulate
    for method in ("temporal", "accumulate"):
        assert (tmp_path / f"example_{method}" / "0003" / "frames.csv").is_file()


@pytest.mark.slow
def test_online_tracking_example(tiny_root):
    out = _run(EXAMPLES[1], tiny_root, 3, "gt", "--frames", 2).splitlines()
    assert EXAMPLES[1].stem == "online_tracking"
    assert len(out) == 4  # 2 frames × 2 tracks
    assert all("2048 out" in line for line in out)


def test_the_public_api_resolves_and_stays_lazy():
    code = ("import sys, kittishape; assert 'torch' not in sys.modules; "
            "names = [getattr(kittishape, n) for n in kittishape.__all__]; print(len(names))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert p.returncode == 0, p.stderr
    assert int(p.stdout) == len(kittishape.__all__)
    with pytest.raises(AttributeError):
        _ = kittishape.no_such_name
