"""The notebooks as stored: no outputs, a size switch first, the public API only.

Executing them is CI's ``pytest --nbmake notebooks/`` (minutes); these checks
are instant. ``python tests/test_notebooks.py --strip`` removes outputs.
"""

import pathlib
import re
import sys

import nbformat
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
EXPECTED = ("paper_case_study", "degradation_heatmaps", "monte_carlo", "autotune")
STRIP = "python tests/test_notebooks.py --strip"
PRIVATE = re.compile(r"asmc_jax\.cli|asmc_jax\.\w*\._|\b(aj|animation|plotting|sweep|tuning|"
                     r"case_study)\._\w")


def _paths():
  return sorted(NOTEBOOKS.glob("*.ipynb"))


def _code(nb):
  return [c.source for c in nb.cells if c.cell_type == "code"]


def test_the_notebooks_are_there():
  assert {p.stem for p in _paths()} >= set(EXPECTED)


@pytest.mark.parametrize("path", _paths(), ids=lambda p: p.name)
def test_stored_without_outputs(path):
  nb = nbformat.read(path, as_version=4)
  nbformat.validate(nb)
  dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code"
           and (c.outputs or c.execution_count is not None)]
  assert not dirty, f"{path.name}: cells {dirty} keep outputs; strip them with: {STRIP}"


@pytest.mark.parametrize("path", _paths(), ids=lambda p: p.name)
def test_first_code_cell_sets_the_size(path):
  nb = nbformat.read(path, as_version=4)
  assert 'FULL = os.environ.get("ASMC_FULL") == "1"' in _code(nb)[0]


@pytest.mark.parametrize("path", _paths(), ids=lambda p: p.name)
def test_uses_the_public_api_and_the_python3_kernel(path):
  nb = nbformat.read(path, as_version=4)
  assert nb.metadata["kernelspec"]["name"] == "python3"
  for source in _code(nb):
    assert not PRIVATE.search(source), f"{path.name}: private name in\n{source}"


@pytest.mark.parametrize("path", _paths(), ids=lambda p: p.name)
def test_sets_up_jax_with_configure(path):
  """``aj.configure`` in the second code cell, no copied cache or x64 boilerplate."""
  nb = nbformat.read(path, as_version=4)
  assert "aj.configure(" in _code(nb)[1]
  for source in _code(nb):
    assert "jax.config.update" not in source, f"{path.name}: use aj.configure in\n{source}"


def strip_outputs(path) -> None:
  """Removes the outputs and execution counts of every code cell of ``path``."""
  nb = nbformat.read(path, as_version=4)
  for cell in nb.cells:
    if cell.cell_type == "code":
      cell.outputs, cell.execution_count = [], None
  nbformat.write(nb, path)


if __name__ == "__main__":
  if sys.argv[1:] != ["--strip"]:
    sys.exit("usage: python tests/test_notebooks.py --strip")
  for notebook in _paths():
    strip_outputs(notebook)
    print(f"stripped {notebook}")
