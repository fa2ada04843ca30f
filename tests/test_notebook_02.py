"""notebooks/02_adaptive_campaign.ipynb runs from top to bottom (nbclient, a fresh kernel).

The notebook's own assertions check that the intervals shrink; here every cell must run
without an error and the key outputs must be there.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "02_adaptive_campaign.ipynb"


def test_notebook_02_executes(tmp_path, tmp_path_factory, monkeypatch):
    cache = tmp_path_factory.getbasetemp() / "jax-compilation-cache"
    cache.mkdir(exist_ok=True)
    # the kernel inherits the environment: share the persistent JAX compilation cache
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(cache))
    monkeypatch.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "\n".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert "joints the rig cannot excite: none" in text
    assert "why: criterion A" in text
    assert "6 experiments, stopped: max_experiments" in text or "stopped: target" in text
    assert any("image/png" in o.get("data", {}) for o in outputs)  # the figure was drawn
