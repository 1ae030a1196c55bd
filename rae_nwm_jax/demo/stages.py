"""The demo's unit of reuse (:class:`Stage`), its progress lines, and its data, encoder, token and training
stages."""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from pathlib import Path

FLOW = "RAE-NWM (flow, Euler)"  # the world model's name in the open-loop table
REG = "DINO-Reg"  # the regression baseline's name
CEM = "CEM + world model"  # the planner's row in run_plan's table
ORACLE = "oracle: MiniWorld renders each candidate"  # the planning-score diagnosis of a perfect world model


def progress(msg: str) -> None:
    """One line of the demo's progress on stdout, ``[demo] msg``, flushed at once."""
    print(f"[demo] {msg}", flush=True)


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Stage:
    """A directory whose content is a pure function of ``inputs``; ``done`` marks it complete.

    A stage whose recorded inputs differ from the current ones is wiped and redone; a stage that was
    interrupted (no ``done`` marker) keeps its partial content so resumable work (the token cache,
    training checkpoints) picks up where it stopped.
    """

    def __init__(self, root: Path, name: str, inputs: dict):
        self.dir = root / name
        self.name = name
        self.inputs = inputs
        self.key = _digest(inputs)
        self._t0 = time.time()
        marker = self.dir / "stage.json"
        if marker.is_file() and json.loads(marker.read_text()).get("key") != self.key:
            progress(f"{name}: inputs changed, redoing it")
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        if not marker.is_file():
            marker.write_text(json.dumps({"key": self.key, "inputs": inputs, "done": False}, default=str, indent=1))

    def start_clock(self) -> None:
        """Count ``seconds`` from now (a stage created long before its work starts)."""
        self._t0 = time.time()

    @property
    def done(self) -> bool:
        return json.loads((self.dir / "stage.json").read_text())["done"]

    def finish(self, result: dict | None = None) -> None:
        """Mark the stage complete; ``seconds`` is the time of the run that completed it, from
        ``started`` to ``finished`` (Unix times)."""
        rec = json.loads((self.dir / "stage.json").read_text())
        finished = time.time()
        rec.update(done=True, result={"seconds": finished - self._t0, "started": self._t0, "finished": finished,
                                      **(result or {})})
        (self.dir / "stage.json").write_text(json.dumps(rec, default=str, indent=1))

    @property
    def result(self) -> dict:
        return json.loads((self.dir / "stage.json").read_text()).get("result", {})


def collect_data(out: Path, d: dict) -> Stage:
    from rae_nwm_jax.runners.data import CollectMiniworldJob, run_collect_miniworld

    st = Stage(out, "data", {k: d[k] for k in ("env", "trajectories", "steps", "render", "seed")})
    if not st.done:
        progress(f"collecting {d['trajectories']} MiniWorld '{d['env']}' trajectories of {d['steps']} frames")
        run_collect_miniworld(CollectMiniworldJob(out=str(st.dir), env=d["env"], trajectories=d["trajectories"],
                                                  seed=d["seed"], steps=d["steps"], width=d["render"][0],
                                                  height=d["render"][1]))  # fmt: skip
        st.finish()
    return st


def make_encoder(out: Path, d: dict, encoder_dir: str | None) -> tuple[Path, bool]:
    """The encoder folder and whether it is the random stand-in."""
    if encoder_dir is not None:
        progress(f"encoder: the pretrained DINOv2 at {encoder_dir}")
        return Path(encoder_dir), False
    import jax
    from transformers import Dinov2WithRegistersConfig

    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted

    st = Stage(out, "encoder", {"random_encoder": d["random_encoder"], "seed": d["seed"]})
    if not st.done:
        hf = Dinov2WithRegistersConfig(**d["random_encoder"])
        params = dinov2.init_params(dinov2.DinoV2Config.from_hf(hf), jax.random.key(d["seed"]))
        save_converted(st.dir / "dinov2", hf.to_json_string(), params)
        st.finish()
    progress("encoder: a RANDOMLY INITIALISED small DINOv2 with registers (no pretrained weights were given; "
         "pass --encoder DIR with a converted or Hugging Face DINOv2 for real features)")
    return st.dir / "dinov2", True


def cache_tokens(out: Path, d: dict, data: Stage, encoder_dir: Path) -> Stage:
    from rae_nwm_jax.data import token_cache
    from rae_nwm_jax.runners.data import CacheTokensJob, run_cache_tokens

    ident = token_cache.encoder_identity(encoder_dir)
    st = Stage(out, "tokens", {"data": data.key, "encoder": ident, "image_size": d["image_size"]})
    if not st.done:
        res = run_cache_tokens(CacheTokensJob(data=str(data.dir), encoder=str(encoder_dir), out=str(st.dir / "cache"),
                                              dtype="float32", batch=32, image_size=d["image_size"],
                                              # the demo's models train on what it caches: raw tokens
                                              # unless the encoder folder brings its statistics
                                              unnormalized=not (encoder_dir / "stats.npz").is_file()))  # fmt: skip
        st.finish({"skipped": sum(res.results["skipped"].values()), "skip_report": res.text})
    return st


def train_config(config: dict, data: Stage, tokens: Stage, objective: str) -> dict:
    cfg = copy.deepcopy(config)
    cfg.pop("demo")
    cfg["data"].update(root=str(data.dir), token_cache=str(tokens.dir / "cache"))
    cfg["train"]["objective"] = objective
    if objective == "dino_reg":
        cfg["train"]["num_steps"] = config["demo"]["dino_reg_steps"]
    return cfg
