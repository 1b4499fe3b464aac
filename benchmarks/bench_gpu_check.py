"""One-shot GPU check of the reference OrderMind; writes one JSON file (``scripts/gpu-check.sh``).

Records, on the first CUDA device (``--smoke``: on CPU at toy sizes, for tests):

- ``inference``: mini and full FPS at 1408 x 1024, bf16 autocast, batch 1, backbone
  compiled (the paper: 21.3 and 5.6 FPS on an RTX 4090), median of timed iterations;
- ``train``: vision-model training samples/s at batch 24 (random images at
  ``--train-scale`` of 1408 x 1024, bf16, one optimizer step per batch);
- ``vision_training``: a short detector-stage run on synthetic boxes
  (``tests.fixtures.synthetic_samples``) with the real trainer: the detection loss of the
  first and last logged steps, and whether it fell;
- ``data_parallel``: ``labelkit train`` samples/s of the vision mini on synthetic shards
  at one process and at every visible GPU (``--nproc N``, NCCL), the same global batch
  of 24, steady state (``train.steady_rate``: after 5 warm-up steps), backbone not
  compiled (compilation would take longer than the timed steps); with one GPU, the
  one-process figure only. ``--smoke``: 1 and 2 CPU processes over gloo;
- ``recipe`` (with ``--recipe CONFIG``): a short run of a training recipe at its
  resolution (configs/ordermind-gpu.toml: 1408 x 1024): build, ``labelkit train``
  samples/s, the model's FPS and val pick-face errors, and 5 closed-loop easy episodes
  of the checkpoint (``recipe_run``).

Every section is timed and guarded: an error (out of memory, a compile failure) is
written into the JSON instead of ending the run.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
import traceback
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root: tests.fixtures

from labelkit.ordermind.model import OrderMind, OrderMindConfig, count_parameters  # noqa: E402
from priors import workspace  # noqa: E402

TOY = dict(stem_channels=8, stage_channels=(8, 16, 16, 32), stage_blocks=(1, 1, 1, 1),
           neck_channels=16, head_channels=16, d_model=32, n_heads=4, order_layers=1,
           memory_size=(2, 3), max_objects=16)  # fmt: skip


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize()


def median_seconds(fn, dev: torch.device, warmup: int, iters: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        sync(dev)
        t0 = time.perf_counter()
        fn()
        sync(dev)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def camera(b: int, w: int, h: int, dev: torch.device) -> tuple:
    k = torch.tensor(workspace.intrinsics(w, h), dtype=torch.float32, device=dev).expand(b, 3, 3)
    t = torch.tensor(workspace.cam_to_world(), dtype=torch.float32, device=dev).expand(b, 4, 4)
    ee = torch.tensor(workspace.ee_start_pose(w, h), dtype=torch.float32, device=dev).expand(b, 7)
    return ee, k, t


def model_for(size: str, smoke: bool, dev: torch.device) -> OrderMind:
    torch.manual_seed(0)
    cfg = OrderMindConfig(**TOY) if smoke else OrderMindConfig.preset(size)
    model = OrderMind(cfg).to(dev)
    if dev.type == "cuda":
        model.backbone.compile()
    return model


def inference(args, dev: torch.device, amp) -> dict:
    w, h = (64, 48) if args.smoke else (workspace.IMAGE_WIDTH, workspace.IMAGE_HEIGHT)
    out = {"width": w, "height": h, "dtype": "bf16" if dev.type == "cuda" else "fp32"}
    for size in ("mini", "full"):
        model = model_for(size, args.smoke, dev).eval()
        image = torch.rand(1, 4, h, w, device=dev)
        ee, k, t = camera(1, w, h, dev)

        def run(model=model, image=image, ee=ee, k=k, t=t):
            return model(image, ee, k, t)

        with torch.no_grad(), amp():
            s = median_seconds(run, dev, args.warmup, args.iters)
        out[size] = {"fps": 1.0 / s, "params": count_parameters(model)}
    out["paper_fps_rtx4090"] = {"mini": 21.3, "full": 5.6}
    return out


def train_rate(args, dev: torch.device, amp) -> dict:
    scale = 1.0 if args.smoke else args.train_scale
    w = 64 if args.smoke else round(workspace.IMAGE_WIDTH * scale)
    h = 48 if args.smoke else round(workspace.IMAGE_HEIGHT * scale)
    batch = 4 if args.smoke else 24
    model = model_for("mini", args.smoke, dev).train()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-4, weight_decay=0.01)
    image = torch.rand(batch, 4, h, w, device=dev)
    ee, k, t = camera(batch, w, h, dev)

    def step() -> None:
        with amp():
            dense = model.dense(image)
            out = model(image, ee, k, t)
            loss = out["scores"].float().square().mean()
            loss = loss + sum(dense[n].float().mean() for n in ("heatmap", "offset", "depth"))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    s = median_seconds(step, dev, 2, args.train_iters)
    return {"batch": batch, "width": w, "height": h, "samples_per_s": batch / s}


def vision_training(args, dev: torch.device) -> dict:
    from labelkit.ordermind import TrainConfig, train
    from labelkit.ordermind.data import DataConfig
    from tests.fixtures.synthetic_samples import synthetic_sample

    w, h, n = (64, 48, 12) if args.smoke else (352, 256, 240)
    rng = np.random.default_rng(0)
    samples = [synthetic_sample(rng, w, h, 8, i) for i in range(n)]
    overrides = TOY if args.smoke else {}
    data = DataConfig(scale=1.0, batch_size=4 if args.smoke else 24, max_objects=16)
    cfg = TrainConfig(variant="vision", model_overrides=overrides, data=data, lr=1e-3,
                      detector_epochs=args.vision_epochs, end_to_end_epochs=0, progress=False,
                      validate=False)  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = train(samples, Path(tmp) / "run", cfg, device=str(dev))
        seconds = time.perf_counter() - t0
    first, last = float(np.mean(res.losses[:3])), float(np.mean(res.losses[-3:]))
    return {"steps": res.steps, "seconds": seconds, "loss_first3": first, "loss_last3": last,
            "fell": last < first, "final": res.final}  # fmt: skip


DP_TOML = """\
[train]
variant = "vision"
lr = 1e-3
detector_epochs = {epochs}
end_to_end_epochs = 0
compile = "off"
progress = false
validate = false
checkpoint_every = 100000
model_overrides = {overrides}

[train.data]
scale = 1.0
batch_size = {batch}
max_objects = 16
"""


def data_parallel(args, dev: torch.device) -> dict:
    """Trainer samples/s at 1 process and at all visible GPUs (smoke: 1 and 2 on CPU)."""
    import os
    import subprocess
    import sys

    from labelkit.ordermind.run_log import read_summary, steady_rate
    from schemas.arrow import SAMPLE_SCHEMA
    from schemas.codec import encode_sample
    from schemas.io import ShardWriter
    from tests.fixtures.synthetic_samples import synthetic_sample

    world = 2 if args.smoke else torch.cuda.device_count()
    w, h, n, batch, epochs = (64, 48, 24, 4, 2) if args.smoke else (352, 256, 480, 24, 3)
    overrides = "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in TOY.items()) + " }"
    out: dict = {"global_batch": batch, "width": w, "height": h, "samples": n,
                 "device": "cpu (gloo)" if args.smoke else "cuda (nccl)"}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        bench = Path(tmp) / "bench"
        rng = np.random.default_rng(0)
        path = bench / "data" / "train" / "easy" / "shard-00000.parquet"
        with ShardWriter(path, SAMPLE_SCHEMA) as writer:
            writer.write_rows(encode_sample(synthetic_sample(rng, w, h, 8, i)) for i in range(n))
        toml = Path(tmp) / "train.toml"
        toml.write_text(DP_TOML.format(epochs=epochs, batch=batch,
                                       overrides=overrides if args.smoke else "{}"))  # fmt: skip
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
        for nproc in sorted({1, world}):
            run = Path(tmp) / f"run-{nproc}"
            workers = 0 if args.smoke else max(1, min(4, (os.cpu_count() or 2) // nproc - 1))
            cmd = [sys.executable, "-m", "labelkit", "train", str(bench), str(toml), "--out",
                   str(run), "--device", "cpu" if args.smoke else "cuda",
                   "--set", f"data.num_workers={workers}"]  # fmt: skip
            if nproc > 1:
                cmd += ["--nproc", str(nproc)]
            t0 = time.perf_counter()
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
            key = f"nproc_{nproc}"
            if done.returncode != 0:
                out[key] = {"error": done.stderr.strip()[-800:]}
                continue
            res = read_summary(run)
            out[key] = {"samples_per_s": steady_rate(run), "samples_per_s_all_steps":
                        res.samples_per_s, "per_process_batch": batch / nproc,
                        "num_workers": workers, "steps": res.steps,
                        "final_loss": res.final.get("loss"),
                        "wall_s": time.perf_counter() - t0}  # fmt: skip
    one, many = out.get("nproc_1", {}), out.get(f"nproc_{world}", {})
    if world > 1 and "samples_per_s" in one and "samples_per_s" in many:
        out["speedup"] = many["samples_per_s"] / one["samples_per_s"]
        out["processes"] = world
    elif world <= 1:
        out["note"] = f"{world} GPU visible: no multi-process figure"
    return out


RECIPE_BUILD = """\
[generate]
seed = 20261222
scenes_per_shard = 4
samples = {{ easy = {samples} }}
[generate.sim]
object_set = "primitives"
width = {width}
height = {height}
renderer = "{renderer}"
states_per_scene = 4
rollout_policy = "sph"
{objects}
[label]
[[label.labelers]]
name = "offline"
provider = "offline"
samples = 3
[aggregate]
val_samples = {val}
[build]
workers = {workers}
"""
"""The short run's benchmark: easy scenes at the recipe's resolution, offline labels."""


def recipe_run(args, dev: torch.device) -> dict:
    """A short run of ``--recipe`` (a ``[train]`` + ``[eval]`` config, e.g.
    configs/ordermind-gpu.toml): build a small benchmark at its ``[eval.scene]``
    resolution, ``labelkit train`` it for ``--recipe-steps`` steps (samples/s, steady
    state), the val figures and model FPS at that resolution (``evaluation.evaluate``:
    median model time, batch 1), then ``--recipe-episodes`` closed-loop easy episodes of
    the checkpoint. ``--smoke``: the same steps on CPU at toy sizes (64 x 48, ``TOY``)."""
    import dataclasses
    import os

    from labelkit.cli import main as labelkit
    from labelkit.closed_loop.config import EvalConfig
    from labelkit.config import load_config
    from labelkit.evaluation import run_eval
    from labelkit.ordermind.evaluation import evaluate
    from labelkit.ordermind.run_log import read_summary, steady_rate

    recipe = Path(args.recipe)
    eval_cfg = load_config(EvalConfig, recipe, section="eval")
    cores = os.cpu_count() or 2
    if args.smoke:
        width, height, renderer, samples, val = 64, 48, "tiny", 12, 4
        objects = "difficulty_objects = { easy = 4, moderate = 6, hard = 8 }"
        overrides = "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in TOY.items()) + " }"
        sets = [f"model_overrides={overrides}", "size=mini", "data.scale=1.0",
                "data.batch_size=2", "data.num_workers=0", "compile=off",
                "detector_epochs=1", "end_to_end_epochs=1", "val_samples=4"]  # fmt: skip
        steps, episodes = 4, 1
        scene = dataclasses.replace(eval_cfg.scene, width=64, height=48, renderer="tiny",
                                    difficulty_objects={"easy": 4, "moderate": 6, "hard": 8})  # fmt: skip
    else:
        width, height, renderer = eval_cfg.scene.width, eval_cfg.scene.height, "auto"
        samples, val, objects = args.recipe_samples, 16, ""
        sets = [f"data.num_workers={max(1, min(8, cores - 2))}", f"val_samples={val}"]
        steps, episodes = args.recipe_steps, args.recipe_episodes
        # the renderer of the short build; the closed loop's model policy runs on the CPU
        # (it has no device setting), so these episodes time the CPU, not the GPU
        scene = dataclasses.replace(eval_cfg.scene, renderer="auto")
    out: dict = {"recipe": str(recipe), "width": width, "height": height, "steps": steps}
    with tempfile.TemporaryDirectory() as tmp:
        build = Path(tmp) / "build.toml"
        build.write_text(RECIPE_BUILD.format(samples=samples, width=width, height=height,
                                             renderer=renderer, objects=objects, val=val,
                                             workers=max(1, min(16, cores)) if not args.smoke
                                             else 1))  # fmt: skip
        t0 = time.perf_counter()
        if labelkit(["build", str(build), "--out", f"{tmp}/build"]) != 0:
            raise RuntimeError("the short run's build failed")
        out["build_s"] = time.perf_counter() - t0
        bench, run = Path(tmp) / "build" / "benchmark", Path(tmp) / "run"
        cmd = ["train", str(bench), str(recipe), "--out", str(run), "--device", dev.type,
               "--max-steps", str(steps), "--set", "progress=false"]  # fmt: skip
        for item in sets:
            cmd += ["--set", item]
        t0 = time.perf_counter()
        if labelkit(cmd) != 0:
            raise RuntimeError("labelkit train of the recipe failed")
        out["train_s"] = time.perf_counter() - t0
        res = read_summary(run)
        v = res.validation
        out.update(samples_per_s=steady_rate(run), samples_per_s_all_steps=res.samples_per_s,
                   final=res.final, validation=None if v is None else vars(v))  # fmt: skip
        ev = evaluate(res.last_checkpoint, bench / "data" / "val", device=dev.type, limit=16)
        out["model_fps"] = ev.fps
        out["val_pick"] = vars(ev.pick)
        cfg = dataclasses.replace(eval_cfg, policies=[f"model:{res.last_checkpoint}"],
                                  difficulties=["easy"], episodes=episodes, scene=scene,
                                  progress=False, workers=1 if args.smoke else min(episodes, cores))  # fmt: skip
        t0 = time.perf_counter()
        report = run_eval(cfg, Path(tmp) / "eval")
        out["eval_s"] = time.perf_counter() - t0
        row = report.rows[0].to_json()
        out["closed_loop"] = {k: row.get(k) for k in ("episodes", "sr", "sr_std", "rc", "od",
                                                     "failures_per_episode")}  # fmt: skip
    return out


def _toml(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(str(x) for x in v) + "]"
    return str(v)


def guarded(name: str, fn) -> dict:
    t0 = time.perf_counter()
    try:
        out = fn()
    except Exception as e:  # noqa: BLE001 - recorded in the JSON, the other checks go on
        out = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc(limit=3)}
    out["wall_s"] = time.perf_counter() - t0
    print(f"{name}: {json.dumps(out, default=str)[:300]}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="JSON file to write")
    ap.add_argument("--smoke", action="store_true", help="CPU, toy sizes (a test of the script)")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--train-iters", type=int, default=10)
    ap.add_argument("--train-scale", type=float, default=0.5)
    ap.add_argument("--vision-epochs", type=int, default=8)
    ap.add_argument("--sections", help="comma-separated subset of the sections (default: all)")
    ap.add_argument("--recipe", type=Path,
                    help="a [train] + [eval] config (configs/ordermind-gpu.toml): adds the "
                    "section 'recipe', a short run of it")  # fmt: skip
    ap.add_argument("--recipe-steps", type=int, default=60)
    ap.add_argument("--recipe-samples", type=int, default=64)
    ap.add_argument("--recipe-episodes", type=int, default=5)
    args = ap.parse_args()
    if args.smoke:
        args.warmup, args.iters, args.train_iters, args.vision_epochs = 1, 2, 2, 2
    dev = torch.device("cpu" if args.smoke or not torch.cuda.is_available() else "cuda")
    if dev.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
    amp = (
        (lambda: torch.autocast("cuda", dtype=torch.bfloat16))
        if dev.type == "cuda"
        else nullcontext
    )
    report = {
        "device": torch.cuda.get_device_name()
        if dev.type == "cuda"
        else platform.processor() or "cpu",
        "torch": torch.__version__,
        "smoke": args.smoke,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    sections = {
        "inference": lambda: inference(args, dev, amp),
        "train": lambda: train_rate(args, dev, amp),
        "vision_training": lambda: vision_training(args, dev),
        "data_parallel": lambda: data_parallel(args, dev),
    }
    if args.recipe is not None:
        sections["recipe"] = lambda: recipe_run(args, dev)
    if args.sections:
        wanted = args.sections.split(",")
        unknown = sorted(set(wanted) - set(sections))
        if unknown:
            ap.error(f"--sections: unknown {unknown}; expected some of {', '.join(sections)}")
        sections = {k: v for k, v in sections.items() if k in wanted}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name, fn in sections.items():  # the file is rewritten after each: a timeout keeps the rest
        report[name] = guarded(name, fn)
        args.out.write_text(json.dumps(report, indent=1, default=str) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
