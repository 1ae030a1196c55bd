"""notebooks/evaluate_checkpoint.ipynb executes top to bottom (nbclient) on a tiny checkpoint,
a synthetic data root and its token cache, all made here; nothing is downloaded."""

from pathlib import Path

import pytest

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.token_cache import cache_tokens
from rae_nwm_jax.model.world_model import WorldModelConfig

from helpers import random_variables, tiny_encode

NOTEBOOK = Path(__file__).parents[1] / "notebooks" / "evaluate_checkpoint.ipynb"


@pytest.mark.slow  # a kernel running every cell
def test_notebook_executes(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    from rae_nwm_jax.model.store import save_world_model

    nwm_format.write_synthetic_dataset(tmp_path / "data", "recon", 3, 20, image_hw=(12, 16), num_test=2)
    cache_tokens(tmp_path / "data", tmp_path / "cache", tiny_encode, encoder_id={"tiny": 1}, image_size=8,
                 dtype="float32", batch_size=8, progress=False)
    wm = WorldModelConfig(in_dim=32, grid=2, hidden=32, depth=1, heads=2, head_hidden=32, head_depth=1,
                          head_heads=2, fourier_dim=8)
    save_world_model(tmp_path / "ckpt", wm, random_variables(wm))
    env = {"RAE_NWM_CHECKPOINT": tmp_path / "ckpt", "RAE_NWM_DATA": tmp_path / "data", "RAE_NWM_DATASET": "recon",
           "RAE_NWM_CACHE": tmp_path / "cache", "RAE_NWM_SAMPLER_STEPS": 2, "RAE_NWM_HORIZONS": "4 8",
           "RAE_NWM_ROLLOUT": 8, "RAE_NWM_MAX_WINDOWS": 2, "RAE_NWM_CEM_SAMPLES": 4, "RAE_NWM_PLAN_HORIZON": 4,
           "RAE_NWM_PLAN_PROBLEMS": 2}
    for k, v in env.items():
        monkeypatch.setenv(k, str(v))
    # Kernel "python3": jupyter_client starts it with this interpreter (sys.executable, the project's
    # virtualenv), in the repository root.
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK.parents[1])}})
    client.execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs)
    assert "2 test trajectories" in text
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 4  # rollout curve, frame grid, metric plot(s), plan plot
    markdown = "".join(o.get("data", {}).get("text/markdown", "") for o in outputs)
    assert "| direct 1s |" in markdown and "| CEM + world model |" in markdown and "| prior mean |" in markdown
