"""VLM labelling benchmark: prompt-image rendering, and engine throughput / CPU on loopback.

Run: ``.venv/bin/python benchmarks/bench_vlm.py`` (about a minute). Prints Markdown tables.

- Rendering: ``render_prompt_image`` on a synthetic 1408 x 1024 frame with 60 boxes
  (tint + outline + ids + encode), against a baseline of encoding the raw frame alone.
- Throughput: the loopback server runs in its own process (so its CPU is not counted)
  with 250 ms latency per answer; the engine labels N requests at concurrency C. The
  fraction is measured / ideal, ideal = C / latency. Baseline: bare ``httpx`` posting the
  same bodies at the same concurrency (no engine, no cache, no parsing).
- Client CPU per request: ``time.process_time`` of this process over the run / requests;
  images are rendered before timing starts, so rendering is excluded (base64, JSON,
  HTTP, parsing, SQLite cache writes are included).
"""

from __future__ import annotations

import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from priors.workspace import IMAGE_HEIGHT, IMAGE_WIDTH  # noqa: E402
from vlm_clients.config import LabelConfig, LabelerConfig, RenderConfig, RetryPolicy  # noqa: E402
from vlm_clients.engine import label_requests  # noqa: E402
from vlm_clients.labels import LabelRequest  # noqa: E402
from vlm_clients.prompt_image import encode_image, render_prompt_image  # noqa: E402
from vlm_clients.providers import PROVIDERS  # noqa: E402

LATENCY_S = 0.25
CONCURRENCY = (1, 16, 64, 256)
N_OBJECTS = 60
RENDER_REPEATS = 15
KEY_ENV = "LABELKIT_BENCH_KEY"


def synthetic_frame(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(H, W, 3) uint8 frame like a render (shaded table, flat boxes, sensor noise) and
    (H, W) uint16 masks of N_OBJECTS rotated boxes, later boxes occluding earlier ones."""
    h, w = IMAGE_HEIGHT, IMAGE_WIDTH
    yy, xx = np.mgrid[0:h, 0:w]
    shade = (150 + 40 * xx / w - 30 * yy / h)[..., None] * np.array([1.0, 0.9, 0.75])
    rgb = shade + rng.normal(0.0, 3.0, (h, w, 3))
    inst = np.zeros((h, w), np.uint16)
    for i in range(1, N_OBJECTS + 1):
        centre = (float(rng.integers(100, w - 100)), float(rng.integers(100, h - 100)))
        size = (float(rng.integers(30, 160)), float(rng.integers(20, 100)))
        pts = cv2.boxPoints((centre, size, float(rng.uniform(0, 180)))).astype(np.int32)
        cv2.fillPoly(inst, [pts], i)
        colour = rng.uniform(40, 230, 3)
        rgb[inst == i] = colour + rng.normal(0.0, 3.0, (int((inst == i).sum()), 3))
    return np.clip(rgb, 0, 255).astype(np.uint8), inst, list(range(1, N_OBJECTS + 1))


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def bench_render(rgb: np.ndarray, inst: np.ndarray, ids: list[int]) -> list[str]:
    rows = ["| rendering (1408x1024, 60 objects) | median ms | vs encode-only |", "|---|---|---|"]
    for fmt in ("jpeg", "png"):
        cfg = RenderConfig(image_format=fmt)
        base = median_ms(lambda cfg=cfg: encode_image(rgb, cfg), RENDER_REPEATS)
        full = median_ms(lambda cfg=cfg: render_prompt_image(rgb, inst, ids, cfg), RENDER_REPEATS)
        size_kb = len(render_prompt_image(rgb, inst, ids, cfg)) / 1024
        rows.append(f"| encode only, {fmt} (baseline) | {base:.1f} | 1.00 |")
        rows.append(
            f"| render + encode, {fmt} ({size_kb:.0f} KiB) | {full:.1f} | {full / base:.2f} |"
        )
    return rows


def start_server() -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "tests.fixtures.loopback", "--latency", str(LATENCY_S)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    line = proc.stdout.readline()
    if not line.startswith("PORT "):
        proc.kill()
        raise RuntimeError(f"loopback server did not start: {line!r}")
    return proc, f"http://127.0.0.1:{int(line.split()[1])}"


def make_requests(n: int, image: bytes, offset: int) -> list[LabelRequest]:
    reqs = []
    for j in range(n):
        ids = list(range(1, N_OBJECTS + 1))
        attrs = [
            {
                "id": i,
                "is_isolated": bool((i + j) % 2),
                "is_local_highest": True,
                "size": "large",
                "box_area": "small",
                "rotation_degree": "small",
                "relative_position_to_robot": round(0.001 * (offset + j) + 0.01 * i, 4),
            }
            for i in ids
        ]
        reqs.append(
            LabelRequest(
                f"bench-{offset + j}", ids, attrs, image, "image/jpeg", (IMAGE_WIDTH, IMAGE_HEIGHT)
            )
        )
    return reqs


def engine_run(url: str, reqs: list[LabelRequest], conc: int, cache: Path) -> tuple[float, float]:
    lab = LabelerConfig(
        name="bench",
        provider="openai",
        base_url=url + "/v1",
        model="bench",
        api_key_env=KEY_ENV,
        samples=1,
        concurrency=conc,
    )
    cfg = LabelConfig(labelers=[lab], retry=RetryPolicy(), trust_env=False)
    for r in reqs:  # prompt text is part of the prompt, built before timing like the image
        _ = r.prompt_text
    c0, t0 = time.process_time(), time.perf_counter()
    res = label_requests(reqs, cfg, cache, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if res.totals.valid != len(reqs):
        raise RuntimeError(f"benchmark run not fully valid: {res.totals} {res.stopped}")
    return len(reqs) / wall, cpu / len(reqs)


async def _raw(url: str, bodies: list[bytes], conc: int) -> None:
    sem = asyncio.Semaphore(conc)
    limits = httpx.Limits(max_connections=conc, max_keepalive_connections=conc)
    async with httpx.AsyncClient(limits=limits, timeout=60.0, trust_env=False) as client:

        async def one(body: bytes) -> None:
            async with sem:
                r = await client.post(
                    url + "/v1/chat/completions",
                    content=body,
                    headers={"content-type": "application/json"},
                )
                r.raise_for_status()

        await asyncio.gather(*(one(b) for b in bodies))


def raw_run(url: str, reqs: list[LabelRequest], conc: int) -> tuple[float, float]:
    """Bare httpx baseline; bodies are prebuilt (base64 + JSON excluded here)."""
    spec = PROVIDERS["openai"]
    from vlm_clients.calls import make_call

    lab = LabelerConfig(name="raw", provider="openai", model="raw", api_key_env=KEY_ENV)
    bodies = [
        spec.build_request(make_call(r, lab, spec, 0, 0, "", 512), url, "").body for r in reqs
    ]
    c0, t0 = time.process_time(), time.perf_counter()
    asyncio.run(_raw(url, bodies, conc))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return len(reqs) / wall, cpu / len(reqs)


def bench_throughput(image: bytes) -> list[str]:
    os.environ[KEY_ENV] = "bench-not-a-key"
    proc, url = start_server()
    rows = [
        "| concurrency | requests | ideal req/s | engine req/s | fraction of ideal | "
        "engine CPU ms/req | bare httpx req/s (baseline) | bare httpx CPU ms/req |",
        "|---|---|---|---|---|---|---|---|",
    ]
    offset = 0
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for conc in CONCURRENCY:
                n = max(32, 4 * conc)
                ideal = conc / LATENCY_S
                raw_rps, raw_cpu = raw_run(url, make_requests(n, image, offset), conc)
                offset += n
                reqs = make_requests(n, image, offset)
                offset += n
                rps, cpu = engine_run(url, reqs, conc, Path(tmp) / f"cache-{conc}.db")
                rows.append(
                    f"| {conc} | {n} | {ideal:.0f} | {rps:.1f} | {rps / ideal:.2f} | "
                    f"{1000 * cpu:.2f} | {raw_rps:.1f} | {1000 * raw_cpu:.2f} |"
                )
    finally:
        proc.kill()
        proc.wait()
    return rows


def bench_cpu(image: bytes, conc: int = 64, n: int = 512) -> list[str]:
    """Client CPU per request at one concurrency, with and without the image bytes."""
    proc, url = start_server()
    rows = [
        f"| client CPU per request (concurrency {conc}, {n} requests) | CPU ms/req | req/s |",
        "|---|---|---|",
    ]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for label, img in (("no image", b""), (f"{len(image) // 1024} KiB JPEG", image)):
                reqs = make_requests(n, img, 10_000 + len(img))
                rps, cpu = engine_run(url, reqs, conc, Path(tmp) / f"cpu-{len(img)}.db")
                rows.append(f"| engine, {label} | {1000 * cpu:.2f} | {rps:.1f} |")
    finally:
        proc.kill()
        proc.wait()
    return rows


def main() -> None:
    rng = np.random.default_rng(0)
    rgb, inst, ids = synthetic_frame(rng)
    print(
        f"# bench_vlm ({time.strftime('%Y-%m-%d')}, {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.1f})\n"
    )
    print("\n".join(bench_render(rgb, inst, ids)))
    image = render_prompt_image(rgb, inst, ids, RenderConfig())
    print(f"\nloopback latency {LATENCY_S * 1000:.0f} ms, image {len(image) / 1024:.0f} KiB JPEG\n")
    print("\n".join(bench_throughput(image)))
    print()
    print("\n".join(bench_cpu(image)))
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
