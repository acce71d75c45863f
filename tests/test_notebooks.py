"""Execute every notebook under notebooks/ with nbclient, in a kernel running this
interpreter (a kernelspec written to a temporary JUPYTER_PATH).

A notebook declares the inputs it needs in its metadata, ``{"dhmlite": {"needs":
["subject", ...]}}``; each need is handed to it as the environment variable
``DHMLITE_<NEED>`` (upper case). Where that variable is already set (say
``DHMLITE_SUBJECT=/path/to/studio``) it is passed through; otherwise a provider below
makes the input (``subject``: a small synthetic subject, built in a second); a need with
neither skips the notebook, saying which.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from tests.curate.subjects import mini_subject

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


PROVIDERS = {"subject": lambda folder: mini_subject(folder)}


def _demo(folder):  # the results notebook: a demo folder on the smallest settings (tests/test_demo.py)
    from tests.test_demo import tiny_demo

    return tiny_demo(folder)


PROVIDERS["demo"] = _demo


@pytest.fixture(scope="session")
def kernel_name(tmp_path_factory) -> str:
    """A kernelspec that runs this very interpreter, found through JUPYTER_PATH."""
    base = tmp_path_factory.mktemp("jupyter")
    spec = base / "kernels" / "dhmlite-test"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "dhmlite (test)", "language": "python",
    }))  # fmt: skip
    os.environ["JUPYTER_PATH"] = os.pathsep.join([str(base), os.environ.get("JUPYTER_PATH", "")])
    return "dhmlite-test"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, kernel_name, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    needs = nb.metadata.get("dhmlite", {}).get("needs", [])
    for need in needs:
        var = f"DHMLITE_{need.upper()}"
        if os.environ.get(var):
            continue
        if need not in PROVIDERS:
            pytest.skip(f"{path.name} needs {need!r}: set {var}")
        monkeypatch.setenv(var, str(PROVIDERS[need](tmp_path / need)))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")  # figures as outputs
    client = NotebookClient(nb, kernel_name=kernel_name, timeout=600,
                            resources={"metadata": {"path": str(tmp_path)}})  # fmt: skip
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]  # fmt: skip
    assert not errors, errors[0].get("evalue")
    images = sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
                 for o in c.get("outputs", []))  # fmt: skip
    assert images >= 1, f"{path.name} drew nothing"
