"""Is the random encoder what limits the demo's planning? The same pipeline on raw pixel patches.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.encoder_ablation.run --demo demo_out --out ablation_pixels [--seeds 0]

For each seed, the demo's flow model is trained again, with the demo's recorded training config
(``train_flow``'s, seed s), on tokens that are **raw pixel patches** instead of the random DINOv2's:
each frame cut into the same 4x4 grid of 14 px patches, each 2x2 average-pooled to 7x7x3 = 147
numbers, minus the frame's mean patch (``experiments.common.pixel_patches``), times one constant
that gives the training split's tokens unit RMS, as the flow's unit-variance noise expects (unscaled,
the centred patches have an RMS near 0.1 and the flow model learns nothing: DINO-style distance
1.00 at every horizon against copy-last's 0.42-0.82); cached with ``data.token_cache.cache_tokens``,
raw, as the demo's random-encoder tokens. Then, on the demo's 33
held-out planning problems with its CEM settings and prior (``eval/jobs.json``), CEM planning and
the planning-score diagnosis (``eval.planning_diagnostics.score_informativeness``) run as in the
demo, and the open loop against copy-last in the pixel-patch space.

Reported: CEM + world model against the prior mean and the random prior sample (paired over
problems, seeds averaged, 95 % t-interval) for both encoders, CEM (pixels) - CEM (random DINOv2), and
the diagnosis (rank correlation of the CEM score with a candidate's ATE and final yaw error). If
the pixel pipeline's CEM beats the prior mean on ATE where the random DINOv2's does not, the encoder
is what limits planning. Prints tables and one ``BENCH_ENCODER_ABLATION {json}`` line.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
from pathlib import Path

import numpy as np

from experiments import common
from experiments.common import pixel_patches


def unit_rms_scale(data_root, dataset: str, size: int, frames: int = 512) -> float:
    """``1 / RMS`` of ``pixel_patches`` over the first ``frames`` frames of the training split."""
    from rae_nwm_jax.data import nwm_format

    images = []
    for name in nwm_format.read_split(nwm_format.default_split_root(data_root), dataset, "train"):
        folder = Path(data_root) / dataset / name
        for i in range(len(list(folder.glob("*.jpg")))):
            images.append(nwm_format.load_frame(folder / f"{i}.jpg", size).astype(np.float32) / 255.0)
            if len(images) == frames:
                break
        if len(images) == frames:
            break
    tokens = pixel_patches(np.stack(images))
    return float(1.0 / np.sqrt(np.mean(tokens ** 2)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--diagnosis-samples", type=int, default=64)
    args = ap.parse_args()

    m, ev, pj, seeds0 = common.start_demo_bench(args.demo)
    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.data import token_cache
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.eval.planning_diagnostics import score_informativeness
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.planning import WorldModelRollout, get_prior
    from rae_nwm_jax.runners.evaluate import run_eval, run_plan
    from rae_nwm_jax.runners.train import TrainJob, run_train
    from rae_nwm_jax.train.checkpoint import trained_config

    demo, out = Path(args.demo), Path(args.out)
    d = common.demo_settings(demo)
    cache = out / "cache"
    scale = unit_rms_scale(demo / "data", ev.dataset, d["image_size"])
    print(f"pixel-patch scale {scale:.3f} (unit RMS on the training split)")
    if not (cache / "index.json").is_file():
        token_cache.cache_tokens(demo / "data", cache, lambda x: scale * pixel_patches(x),
                                 encoder_id={"name": "pixel patches 4x4, pool 2", "scale": scale, "stats_sha256": None},
                                 image_size=d["image_size"], dtype="float32", batch_size=32)

    plans = {"pixel patches": {}, "random DINOv2": {}}
    diag, open_loop = {}, {}
    for s in args.seeds:
        run = training_stage("flow", s, seeds0)  # the demo's flow run of seed s
        cfg = copy.deepcopy(trained_config(demo / run))
        cfg["data"].update(token_cache=str(cache), root=str(demo / "data"))
        cfg["model"]["in_dim"] = int(np.asarray(pixel_patches(np.zeros((1, d["image_size"], d["image_size"], 3)))).shape[-1])
        cfg["train"].update(progress=True, tensorboard=False)
        cfg.pop("sampler", None)
        work = out / f"train_flow_seed{s}"
        run_train(TrainJob(config=cfg, workdir=str(work)))
        job = dataclasses.replace(pj, checkpoint=str(work), cache=str(cache), out=str(out / f"planning_seed{s}"), seed=s)
        plans["pixel patches"][s] = run_plan(job).results
        # the random DINOv2's: the demo's own planning run of this seed, on the same problems
        sub = "planning" if s == seeds0[0] else f"planning_{run}"
        plans["random DINOv2"][s] = json.loads((demo / "eval" / sub / "plan_metrics.json").read_text())
        job = dataclasses.replace(ev, checkpoint=str(work), cache=str(cache), out=str(out / f"open_loop_seed{s}"), seed=s)
        res = run_eval(job).results
        open_loop[s] = {f"{mode} {m['seconds']:g}s": (m["dino"]["mean"], m["copy_last"]["mean"])
                        for mode, per in res.items() if mode == "direct" or mode.startswith("rollout_")
                        for m in per.values() if isinstance(m, dict) and "dino" in m}
        wm = load_world_model(work)
        trajs = load_trajectories(ev.data, ev.dataset, ev.split, cache=str(cache))
        diag[s] = score_informativeness(
            wm.variables, trajs, rollout_fn=WorldModelRollout(wm.apply_fn, wm.sampler_for(pj.sampler, pj.sampler_steps)),
            cfg=pj.cem, prior=get_prior(pj.prior), key=jax.random.key(s), context=wm.cfg.context, every=pj.every,
            samples=args.diagnosis_samples, top=pj.cem.num_elites)["mean"]

    def per(name, row, metric):
        return np.stack([np.asarray(plans[name][s]["per_problem"][row][metric]) for s in args.seeds])

    claims = {}
    for metric in ("ate", "final_yaw_err"):
        for name in plans:
            cem = per(name, "CEM + world model", metric)
            claims[f"CEM ({name}) - prior mean ({metric})"] = paired(cem, per(name, "prior mean", metric))
            claims[f"CEM ({name}) - random prior sample ({metric})"] = paired(cem, per(name, "random (prior sample)",
                                                                                     metric))
        claims[f"CEM (pixel patches) - CEM (random DINOv2) ({metric})"] = paired(
            per("pixel patches", "CEM + world model", metric), per("random DINOv2", "CEM + world model", metric))
    print(f"\nseeds {args.seeds}; {next(iter(claims.values()))['units']} held-out problems\n")
    print("| comparison | difference [95 % interval] | verdict |\n|---|---|---|")
    for name, c in claims.items():
        print(f"| {name} | {fmt(c)} | {c['verdict']} |")
    print("\nPlanning-score diagnosis (pixel patches), per seed: rho(score, ATE), rho(score, final yaw err)")
    for s, g in diag.items():
        print(f"  seed {s}: {g['rho_ate']:.2f}, {g['rho_yaw']:.2f}")
    print("\nOpen loop in the pixel-patch space (DINO-style distance, flow vs copy last), seed mean:")
    for h in open_loop[args.seeds[0]]:
        f = np.mean([open_loop[s][h][0] for s in args.seeds])
        c = np.mean([open_loop[s][h][1] for s in args.seeds])
        print(f"  {h}: {f:.3f} vs {c:.3f}")
    print("BENCH_ENCODER_ABLATION " + json.dumps({"machine": m, "args": vars(args), "claims": claims, "diagnosis": diag,
                                                  "open_loop": open_loop}, default=float))


if __name__ == "__main__":
    main()
