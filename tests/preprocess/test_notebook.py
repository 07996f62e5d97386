"""notebooks/inspect-stores.ipynb runs headless on the tiny test world's stores."""

import json
from pathlib import Path

from pipeline_world import config_text

from adaptlps.preprocess.config import load_config
from adaptlps.preprocess.runner import Pipeline

NOTEBOOK = Path(__file__).parents[2] / "notebooks" / "inspect-stores.ipynb"


def test_committed_notebook_has_no_outputs():
    nb = json.loads(NOTEBOOK.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code and all(not c["outputs"] and c["execution_count"] is None for c in code)


def test_inspect_stores_runs_on_a_pipeline_run(tmp_path, world_roots, monkeypatch):
    # The dev extra installs these: a missing one fails here rather than skipping unseen.
    import nbclient
    import nbformat

    config = tmp_path / "pipelines.toml"
    config.write_text(config_text(world_roots["src"], world_roots["tgt"], tmp_path))
    cfg = load_config(config)
    Pipeline(cfg, progress=False).virtual_scans(cfg.pair())
    # The kernel inherits this environment: the notebook reads the run's config.
    monkeypatch.setenv("ADAPTLPS_CONFIG", str(config))
    monkeypatch.setenv("ADAPTLPS_SOURCE", "a")
    monkeypatch.setenv("ADAPTLPS_TARGET", "b")
    # ipykernel's inline backend turns each figure into an output; a backend set from outside
    # (MPLBACKEND=agg on CI) would swallow them.
    monkeypatch.delenv("MPLBACKEND", raising=False)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()  # raises CellExecutionError naming the cell that failed
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    # Five figures: the map, a mesh, the virtual scan's stage images, its channels, virtual
    # against target (the tiny world has a moving car, so there is a mesh to draw).
    figures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(figures) == 5
    text = "".join(o.get("text", "") for o in outputs)
    assert "of pixels return" in text and "no dynamic instance" not in text
