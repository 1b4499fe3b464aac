"""Data-parallel training: N gloo processes on CPU take the same steps as one.

The in-process tests fork two processes that join a gloo group through a FileStore
(no torchrun, no second import of torch: a few seconds each); the slow ones run the
real command, ``labelkit train --nproc 2`` through torchrun.
"""

import csv
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
dist = torch.distributed

from labelkit.cli import main  # noqa: E402
from labelkit.ordermind import TrainConfig, train  # noqa: E402
from labelkit.ordermind.data import CenterNetTargets, DataConfig  # noqa: E402
from labelkit.ordermind.distributed import share  # noqa: E402
from labelkit.ordermind.privileged import ObjectBatches, ObjectTable  # noqa: E402
from labelkit.ordermind.run_log import read_steps  # noqa: E402
from schemas.arrow import SAMPLE_SCHEMA  # noqa: E402
from schemas.codec import encode_sample  # noqa: E402
from schemas.io import ShardWriter  # noqa: E402
from schemas.torch_dataset import Augment, GlobalBatches  # noqa: E402
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
W, H, ROWS = 64, 48, 12
TINY_VISION = dict(stem_channels=8, stage_channels=[8, 16, 16, 32], stage_blocks=[1, 1, 1, 1],
                   neck_channels=16, head_channels=16, d_model=32, n_heads=4, order_layers=1,
                   knn_k=3, memory_size=[2, 3], max_objects=8)  # fmt: skip
PRIVILEGED_TOML = """\
[train]
variant = "privileged"
end_to_end_epochs = {epochs}
checkpoint_every = {every}
progress = false
validate = false
model_overrides = {{ d_model = 32, n_heads = 4, order_layers = 1, knn_k = 3, max_objects = 8 }}

[train.data]
batch_size = 4
max_objects = 8
"""

VISION_TOML = """\
[train]
variant = "vision"
progress = false
validate = false
model_overrides = { stem_channels = 8, stage_channels = [8, 16, 16, 32], neck_channels = 16, \
head_channels = 16, d_model = 32, n_heads = 4, order_layers = 1, knn_k = 3, max_objects = 8 }

[train.data]
scale = 1.0
batch_size = 4
max_objects = 8
"""


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A benchmark export of 12 train rows, one row per row group."""
    root = tmp_path_factory.mktemp("bench")
    rng = np.random.default_rng(0)
    path = root / "data" / "train" / "easy" / "shard-00000.parquet"
    with ShardWriter(path, SAMPLE_SCHEMA, target_row_group_bytes=1) as w:
        w.write_rows(encode_sample(synthetic_sample(rng, W, H, 5, i)) for i in range(ROWS))
    return root


def privileged_cfg(**kw) -> TrainConfig:
    data = DataConfig(batch_size=4, max_objects=8)
    base = dict(variant="privileged", data=data, end_to_end_epochs=3, progress=False,
                validate=False,
                model_overrides=dict(d_model=32, n_heads=4, order_layers=1, knn_k=3, max_objects=8))  # fmt: skip
    return TrainConfig(**{**base, **kw})


def vision_cfg() -> TrainConfig:
    data = DataConfig(scale=1.0, batch_size=4, max_objects=8, augment=Augment())
    return TrainConfig(model_overrides=TINY_VISION, data=data, detector_epochs=1,
                       end_to_end_epochs=1, progress=False, validate=False)  # fmt: skip


def _rank_main(rank, world, store, args, queue):
    dist.init_process_group("gloo", store=dist.FileStore(store, world), rank=rank, world_size=world)
    try:
        result = train(*args)
        queue.put((rank, result.losses, result.steps))
    except BaseException as e:  # report, so the test fails instead of hanging
        queue.put((rank, repr(e), -1))
    finally:
        dist.destroy_process_group()


def train_on_ranks(world: int, tmp_path: Path, *args):
    """``train(*args)`` on ``world`` forked processes of one gloo group; rank 0's
    (losses, steps) after checking that every rank saw the same."""
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    store = tmp_path / f"store-{time.monotonic_ns()}"
    procs = [ctx.Process(target=_rank_main, args=(r, world, str(store), args, queue))
             for r in range(world)]  # fmt: skip
    for p in procs:
        p.start()
    try:
        got = dict(
            (r, (losses, steps)) for r, losses, steps in (queue.get(timeout=120) for _ in procs)
        )
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()
    for r, (losses, _) in got.items():
        assert not isinstance(losses, str), f"rank {r}: {losses}"
    assert all(got[r] == got[0] for r in got), "every rank reports the global loss"
    return got[0]


def rel(a, b) -> float:
    return float(np.max(np.abs(np.subtract(a, b)) / np.abs(b)))


# ----------------------------------------------------------------------------- batches


def test_share_splits_a_batch_into_contiguous_near_equal_parts():
    for n in range(0, 11):
        for world in (1, 2, 3, 4):
            parts = [share(n, world, r) for r in range(world)]
            assert parts[0][0] == 0 and parts[-1][1] == n
            assert all(a[1] == b[0] for a, b in zip(parts, parts[1:], strict=False))
            sizes = [hi - lo for lo, hi in parts]
            assert max(sizes) - min(sizes) <= 1


def test_global_batches_do_not_depend_on_processes_or_workers(bench):
    def batches(world, rank, workers=0, start=0):
        ds = GlobalBatches(bench / "data" / "train", 5, seed=3, rank=rank, world_size=world)
        ds.set_epoch(1, start=start)
        loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers)
        return [(b["sample_id"], b["batch_rows"], b["empty_share"]) for b in loader]

    one = batches(1, 0)
    assert [rows for _, rows, _ in one] == [5, 5, 2]
    assert len({i for ids, _, _ in one for i in ids}) == ROWS
    for world in (2, 3):
        ranks = [batches(world, r) for r in range(world)]
        for k, (ids, rows, _) in enumerate(one):
            mine = [ranks[r][k] for r in range(world)]
            assert all(m[1] == rows for m in mine)
            real = [m[0] for m in mine if not m[2]]
            assert [i for part in real for i in part] == ids  # the shares, in rank order
    # the last batch holds 2 rows: the third of 3 ranks gets a stand-in of its first row
    third = batches(3, 2)[-1]
    assert third[2] and third[0] == one[-1][0][:1]
    assert batches(1, 0, workers=2) == one
    assert batches(2, 1, workers=2) == batches(2, 1)
    assert batches(1, 0, start=5) == one[1:]


def test_object_batches_shares_cover_the_global_batch(bench):
    table = ObjectTable.from_benchmark(bench, "train")
    whole = [b["obj_id"][b["obj_mask"]].tolist() for b in ObjectBatches(table, 4, 8, 3, True)]
    parts = [list(ObjectBatches(table, 4, 8, 3, True, rank=r, world_size=2)) for r in range(2)]
    for k, ids in enumerate(whole):
        got = [i for r in range(2) for i in parts[r][k]["obj_id"][parts[r][k]["obj_mask"]].tolist()]
        assert got == ids and parts[0][k]["batch_rows"] == 4


# ----------------------------------------------------------------------------- training


def test_two_processes_train_like_one_and_resume_on_another_count(bench, tmp_path):
    cfg = privileged_cfg()
    straight = train(bench, tmp_path / "one", cfg, max_steps=5).losses
    two, steps = train_on_ranks(2, tmp_path, bench, tmp_path / "two", cfg, 5)
    assert steps == 5 and rel(two, straight) < 1e-5
    names = sorted(f.name for f in (tmp_path / "two").iterdir())
    assert names == sorted(f.name for f in (tmp_path / "one").iterdir())
    assert [s for s, _ in read_steps(tmp_path / "two")] == [1, 2, 3, 4, 5]  # one writer
    # started on 2 processes, resumed on 1 (and the other way): the same next steps
    train_on_ranks(2, tmp_path, bench, tmp_path / "a", cfg, 3)
    resumed = train(bench, tmp_path / "a", cfg, max_steps=5)
    assert resumed.steps == 5 and rel(resumed.losses, straight[3:]) < 1e-5
    train(bench, tmp_path / "b", cfg, max_steps=3)
    resumed, steps = train_on_ranks(2, tmp_path, bench, tmp_path / "b", cfg, 5)
    assert steps == 5 and rel(resumed, straight[3:]) < 1e-5
    assert [s for s, _ in read_steps(tmp_path / "b")] == [1, 2, 3, 4, 5]
    ckpt = torch.load(tmp_path / "b" / "last.pt", weights_only=True)  # tensors and plain data
    assert ckpt["state"]["step"] == 5 and ckpt["world_size"] == 2


def test_with_dropout_a_resume_on_the_same_processes_is_exact(bench, tmp_path):
    """Each process keeps its own RNG stream (dropout masks); last.pt holds all of them."""
    overrides = dict(d_model=32, n_heads=4, order_layers=1, knn_k=3, max_objects=8, dropout=0.3)
    cfg = privileged_cfg(model_overrides=overrides)
    straight, _ = train_on_ranks(2, tmp_path, bench, tmp_path / "a", cfg, 5)
    train_on_ranks(2, tmp_path, bench, tmp_path / "b", cfg, 3)
    resumed, steps = train_on_ranks(2, tmp_path, bench, tmp_path / "b", cfg, 5)
    assert steps == 5 and resumed == straight[3:]
    assert len(torch.load(tmp_path / "b" / "last.pt", weights_only=True)["rank_rng"]) == 2


def test_vision_on_a_cache_two_processes_match_one(bench, tmp_path):
    cache = tmp_path / "cache"
    assert main(["cache", str(bench), "--scale", "1.0", "--out", str(cache)]) == 0
    cfg = vision_cfg()  # 3 detector steps, then 3 end-to-end steps with batch norm synced
    one = train(cache, tmp_path / "one", cfg, max_steps=4).losses
    two, _ = train_on_ranks(2, tmp_path, cache, tmp_path / "two", cfg, 4)
    assert rel(two, one) < 1e-4


def test_the_train_command_reads_a_cache_folder(bench, tmp_path, capsys):
    cache = tmp_path / "cache"
    assert main(["cache", str(bench), "--scale", "1.0", "--out", str(cache)]) == 0
    vision = tmp_path / "v.toml"
    vision.write_text(VISION_TOML)
    assert main(["train", str(cache), str(vision), "--out", str(tmp_path / "v"),
                 "--max-steps", "1"]) == 0  # fmt: skip
    assert "1 steps in all" in capsys.readouterr().out
    privileged = tmp_path / "p.toml"
    privileged.write_text(PRIVILEGED_TOML.format(epochs=1, every=1000))
    assert main(["train", str(cache), str(privileged), "--out", str(tmp_path / "p")]) == 2
    assert "train the privileged model on the benchmark" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_an_empty_share_counts_for_nothing(bench, tmp_path):
    """A global batch of 2 rows on 3 processes: the third trains a weight-0 stand-in."""
    cfg = privileged_cfg(data=DataConfig(batch_size=5, max_objects=8))  # 12 rows: 5, 5, 2
    one = train(bench, tmp_path / "one", cfg, max_steps=4).losses
    three, _ = train_on_ranks(3, tmp_path, bench, tmp_path / "three", cfg, 4)
    assert rel(three, one) < 1e-5


def test_cnn_targets_are_picklable_for_workers():
    import pickle

    assert pickle.loads(pickle.dumps(CenterNetTargets(DataConfig()))).cfg == DataConfig()


# ----------------------------------------------------------------------------- the command


def test_nproc_bad_input_exits_2_and_writes_nothing(bench, tmp_path, capsys):
    cfg = tmp_path / "p.toml"
    cfg.write_text(PRIVILEGED_TOML.format(epochs=1, every=1000))
    run = tmp_path / "run"
    assert main(["train", str(bench), str(cfg), "--out", str(run), "--nproc", "0"]) == 2
    assert "--nproc 0" in capsys.readouterr().err
    assert main(["train", str(bench), str(cfg), "--out", str(run), "--nproc", "5"]) == 2
    assert "at least one row per process" in capsys.readouterr().err
    assert not run.exists()


def test_nproc_beyond_the_cores_or_memory_is_refused_before_torchrun(
    bench, tmp_path, capsys, monkeypatch
):
    from labelkit.ordermind import distributed

    cfg = tmp_path / "p.toml"
    cfg.write_text(PRIVILEGED_TOML.format(epochs=1, every=1000))
    run = tmp_path / "run"
    launched = []
    monkeypatch.setattr(distributed, "launch", lambda *a: launched.append(a) or 0)
    cores = len(os.sched_getaffinity(0))
    args = ["train", str(bench), str(cfg), "--out", str(run), "--device", "cpu", "--nproc"]
    assert main([*args, str(cores + 1)]) == 2
    err = capsys.readouterr().err
    assert f"--nproc {cores + 1}: this machine has {cores} CPU core" in err
    assert len(err.strip().splitlines()) == 1
    monkeypatch.setattr(distributed, "available_memory_bytes", lambda: 2**29)  # 0.5 GiB
    monkeypatch.setattr(distributed.os, "sched_getaffinity", lambda pid: set(range(64)))
    assert main([*args, "2"]) == 2
    err = capsys.readouterr().err
    assert "0.5 GiB is available; use at most --nproc 1" in err
    assert launched == [] and not run.exists()


def test_a_tampered_resume_checkpoint_is_one_line_before_torchrun(
    bench, tmp_path, capsys, monkeypatch
):
    from labelkit.ordermind import distributed

    cfg = tmp_path / "p.toml"
    cfg.write_text(PRIVILEGED_TOML.format(epochs=1, every=1000))
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(b"PK\x03\x04 not a checkpoint any more")
    launched = []
    monkeypatch.setattr(distributed, "launch", lambda *a: launched.append(a) or 0)
    monkeypatch.setattr(distributed, "check_cpu_processes", lambda nproc, device: None)
    assert main(["train", str(bench), str(cfg), "--out", str(run), "--nproc", "2"]) == 2
    err = capsys.readouterr().err
    assert "last.pt" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert launched == []


def test_a_process_torchrun_started_ends_when_torchrun_dies(tmp_path):
    """torchrun starts each process in a session of its own: when torchrun is killed,
    nothing else would end them."""
    psutil = pytest.importorskip("psutil")
    child = (
        "from labelkit.ordermind.distributed import watch_launcher; import time; "
        "watch_launcher(); print('watching', flush=True); time.sleep(120)"
    )
    agent = (
        "import subprocess, sys, time; "
        f"p = subprocess.Popen([sys.executable, '-c', {child!r}], start_new_session=True); "
        "print(p.pid, flush=True); time.sleep(120)"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-c", agent], env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        worker = psutil.Process(int(proc.stdout.readline()))
        assert proc.stdout.readline().strip() == "watching"  # the worker shares the pipe
        proc.kill()
        proc.wait(timeout=10)
        gone, alive = psutil.wait_procs([worker], timeout=15)
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    for p in alive:
        p.kill()
    assert alive == [] and gone == [worker]


def _labelkit(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "labelkit", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)  # fmt: skip


@pytest.mark.slow
def test_torchrun_two_gloo_processes_equal_one_and_rank0_alone_writes(bench, tmp_path):
    cfg = tmp_path / "p.toml"
    cfg.write_text(PRIVILEGED_TOML.format(epochs=3, every=2))
    one = tmp_path / "one"
    assert main(["train", str(bench), str(cfg), "--out", str(one), "--max-steps", "5"]) == 0
    two = tmp_path / "two"
    p = _labelkit("train", str(bench), str(cfg), "--out", str(two), "--max-steps", "5",
                  "--nproc", "2")  # fmt: skip
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    assert out.count("trained OrderMind") == 1 and "on 2 processes" in out  # rank 0 prints
    a, b = read_steps(one), read_steps(two)
    assert [s for s, _ in b] == [1, 2, 3, 4, 5]  # one row per step: one writer
    assert rel([x for _, x in b], [x for _, x in a]) < 1e-5
    assert sorted(f.name for f in two.iterdir()) == sorted(f.name for f in one.iterdir())
    with open(two / "metrics.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 1  # one epoch ended, logged once


@pytest.mark.slow
def test_kill_9_of_one_rank_stops_the_run_and_a_rerun_resumes(bench, tmp_path):
    cfg = tmp_path / "long.toml"
    cfg.write_text(PRIVILEGED_TOML.format(epochs=1000, every=2))
    run = tmp_path / "run"
    p = _labelkit("train", str(bench), str(cfg), "--out", str(run), "--nproc", "2")
    try:
        deadline = time.monotonic() + 240
        while len(read_steps(run)) < 6 and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.5)
        assert p.poll() is None and (run / "last.pt").is_file()
        victim = _rank_process(p.pid, local_rank=1)
        os.kill(victim, signal.SIGKILL)
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 1
    last = err.strip().splitlines()[-1]
    assert last.startswith("labelkit train: error: training on 2 processes stopped")
    assert "holds step" in last and "rerun the same command to resume" in last
    saved = torch.load(run / "last.pt", weights_only=True)["state"]["step"]
    resumed = train(bench, run, _toml_cfg(cfg), max_steps=saved + 2)
    assert resumed.steps == saved + 2 and len(resumed.losses) == 2


def _toml_cfg(path: Path) -> TrainConfig:
    from labelkit.config import load_config

    return load_config(TrainConfig, path, section="train")


def _rank_process(root: int, local_rank: int) -> int:
    """The pid of the descendant of ``root`` that torchrun started as ``local_rank``."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    todo, seen = [root], []
    while todo:
        pid = todo.pop()
        seen.append(pid)
        todo += children.get(pid, [])
    for pid in seen:
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"LOCAL_RANK={local_rank}".encode() in env:
            return pid
    raise AssertionError(f"no process with LOCAL_RANK={local_rank} under {root}")


@pytest.mark.slow
def test_study_training_cell_on_two_processes_equals_one(bench, tmp_path, capsys):
    import json
    import shutil

    from labelkit.studies.library import Study, StudySettings, train_cell

    b = tmp_path / "bench"
    shutil.copytree(bench, b)
    manifest = json.loads((b / "manifest.json").read_text())
    (b / "manifest.json").write_text(json.dumps({**manifest, "lineage_hash": "test"}))
    settings = StudySettings(max_steps=4)
    cfg = privileged_cfg()
    cells = {}
    for nproc in (None, 2):
        study = Study(tmp_path / f"study-{nproc}", tmp_path / "s.toml", {}, settings, None,
                      nproc=nproc)  # fmt: skip
        cells[nproc] = train_cell(study, "privileged", cfg, b)
    one, two = cells[None], cells[2]
    assert one["steps"] == two["steps"] == 4
    assert Path(two["checkpoint"]).is_file() and "study-2" in two["checkpoint"]
    assert rel(two["final"]["loss"], one["final"]["loss"]) < 1e-5
    run = Path(two["checkpoint"]).parent
    assert rel([x for _, x in read_steps(run)], train(b, tmp_path / "ref", cfg, 4).losses) < 1e-5
