"""The notebooks of notebooks/ run top to bottom (nbclient, a fresh kernel each) with the short
settings of their parameter cell (NMPC_NOTEBOOK_SHORT=1), in a temporary working directory; each
notebook asserts its own results (no fall, RTI converging to the SQP, finite-difference check of
the tuning gradient, ...), so a failing assertion fails the test.  They are stored without
outputs."""

import os
import pathlib

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
NAMES = ("01_quickstart", "02_closed_loop", "03_sweep", "04_tuning")


def _read(name):
    return nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)


def test_notebooks_are_stored_without_outputs_and_have_a_short_switch():
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == sorted(NAMES)
    for name in NAMES:
        nb = _read(name)
        nbformat.validate(nb)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert all(not c.outputs and c.execution_count is None for c in code), name
        assert any('os.environ.get("NMPC_NOTEBOOK_SHORT") == "1"' in c.source for c in code), name


# 02 (an MJX closed loop over a pallet, test_sim's ground) and 04 (forward-mode tuning,
# test_tune's) each compile programs of their own for 1.5-2.5 min of a 2-core machine: they run
# with -m slow.
SLOW = {"02_closed_loop", "04_tuning"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n
                                  for n in NAMES])
def test_notebook_runs(name, tmp_path, monkeypatch):
    monkeypatch.setenv("NMPC_NOTEBOOK_SHORT", "1")
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    # The kernel imports nmpc_jax from the repository even without an installed package.
    root = str(NOTEBOOKS.parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        p for p in (root, os.environ.get("PYTHONPATH", "")) if p))
    nb = _read(name)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
              if o.output_type == "error"]
    assert not errors
