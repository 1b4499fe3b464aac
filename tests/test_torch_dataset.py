"""Streaming and map-style torch datasets over real benchmark shards, and augmentation."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

torch = pytest.importorskip("torch")

from schemas.arrow import SAMPLE_SCHEMA  # noqa: E402
from schemas.augment import hflip_sample  # noqa: E402
from schemas.codec import encode_sample  # noqa: E402
from schemas.io import ShardWriter, shard_path  # noqa: E402
from schemas.torch_dataset import (  # noqa: E402
    Augment,
    BenchmarkDataset,
    StreamingBenchmark,
    list_row_groups,
    resize_sample,
    sample_arrays,
)
from tests.fixtures.synthetic_samples import synthetic_sample  # noqa: E402

W, H, N_OBJ = 44, 32, 4


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """Two shards x 5 rows, one row group per 2 rows (small target bytes)."""
    root = tmp_path_factory.mktemp("bench")
    rng = np.random.default_rng(0)
    for shard in range(2):
        with ShardWriter(shard_path(root, shard), SAMPLE_SCHEMA, target_row_group_bytes=1) as w:
            w.write_rows(
                encode_sample(synthetic_sample(rng, W, H, N_OBJ, 5 * shard + i)) for i in range(5)
            )
    return root


def ids(items) -> list[str]:
    return [x["sample_id"] for x in items]


def test_row_groups_come_from_metadata(bench):
    groups = list_row_groups(bench)
    assert sum(g.rows for g in groups) == 10 and len(groups) == 10
    assert [g.start for g in groups] == list(range(10))


def test_streaming_covers_every_row_once_and_reshuffles_per_epoch(bench):
    ds = StreamingBenchmark(bench, seed=3)
    ds.set_epoch(0)
    e0 = ids(ds)
    ds.set_epoch(1)
    e1 = ids(ds)
    ds.set_epoch(0)
    assert ids(ds) == e0  # deterministic
    assert sorted(e0) == sorted(e1) and len(set(e0)) == 10 and e0 != e1


def test_streaming_splits_over_workers_and_ranks(bench):
    ds = StreamingBenchmark(bench, seed=1)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2)
    got = [s for b in loader for s in b["sample_id"]]
    assert sorted(got) == sorted(ids(StreamingBenchmark(bench, seed=1)))
    ranks = [ids(StreamingBenchmark(bench, seed=1, rank=r, world_size=3)) for r in range(3)]
    assert len({len(r) for r in ranks}) == 1  # lockstep
    flat = [s for r in ranks for s in r]
    assert len(flat) == len(set(flat))


def test_streaming_resume_skips_consumed_rows(bench):
    ds = StreamingBenchmark(bench, seed=2)
    ds.set_epoch(4)
    full = ids(ds)
    ds.set_epoch(4, skip={0: 3})
    assert ids(ds) == full[3:]


def test_map_style_dataset_reads_by_index(bench):
    ds = BenchmarkDataset(bench)
    assert len(ds) == 10
    item = ds[7]
    assert item["image"].shape == (4, H, W) and item["obj_mask"].sum() == N_OBJ
    ranks = item["obj_rank"][:N_OBJ]
    assert sorted(ranks.tolist()) == list(range(N_OBJ))


def test_hflip_keeps_image_and_poses_consistent():
    s = synthetic_sample(np.random.default_rng(5), W, H, N_OBJ)
    f = hflip_sample(s)
    for o in f.objects:
        c = np.asarray(o.center_cam)
        uv = (f.intrinsics @ c)[:2] / c[2]
        assert f.instances[int(uv[1]), int(uv[0])] == o.id  # projected centre lands on its mask
        cam = np.linalg.inv(f.cam_to_world) @ np.append(o.center_world, 1.0)
        np.testing.assert_allclose(cam[:3], c, atol=1e-9)  # world and camera centres agree
        ys, xs = np.nonzero(f.instances == o.id)
        assert o.bbox_2d == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    back = hflip_sample(f)
    np.testing.assert_array_equal(back.rgb, s.rgb)
    np.testing.assert_allclose(back.ee_pose[:3], s.ee_pose[:3], atol=1e-12)
    for a, b in zip(back.objects, s.objects, strict=True):
        np.testing.assert_allclose(a.center_world, b.center_world, atol=1e-12)
        twin = (
            Rotation.from_quat(a.quat_world).as_matrix().T
            @ Rotation.from_quat(b.quat_world).as_matrix()
        )
        np.testing.assert_allclose(
            np.abs(twin), np.eye(3), atol=1e-9
        )  # same box, axes maybe flipped
    dist = [np.linalg.norm(np.subtract(o.center_world, f.ee_pose[:3])) for o in f.objects]
    dist0 = [np.linalg.norm(np.subtract(o.center_world, s.ee_pose[:3])) for o in s.objects]
    np.testing.assert_allclose(dist, dist0)  # a mirror keeps distances to the robot


def test_augment_is_seeded_and_resize_scales_intrinsics():
    s = synthetic_sample(np.random.default_rng(6), W, H, N_OBJ)
    aug = Augment(hflip_prob=0.5)
    a = aug(s, np.random.default_rng([0, 1, 2]))
    b = aug(s, np.random.default_rng([0, 1, 2]))
    np.testing.assert_array_equal(a.rgb, b.rgb)
    r = resize_sample(s, 0.5)
    assert r.rgb.shape == (H // 2, W // 2, 3)
    np.testing.assert_allclose(r.intrinsics[:2], s.intrinsics[:2] * 0.5)
    with pytest.raises(ValueError, match="hflip_prob"):
        Augment(hflip_prob=2.0)
    with pytest.raises(ValueError, match="max_objects"):
        sample_arrays(s, max_objects=2)


def test_compact_arrays_make_the_same_image_on_the_device():
    from schemas.torch_dataset import image_from_compact

    s = synthetic_sample(np.random.default_rng(4), W, H, N_OBJ, 0)
    full = sample_arrays(s)
    compact = sample_arrays(s, compact=True)
    assert "image" not in compact and compact["rgb"].dtype == np.uint8
    assert compact["rgb"].shape == (3, H, W) and compact["depth"].shape == (1, H, W)
    batch = torch.utils.data.default_collate([compact, compact])
    image = image_from_compact(batch)
    assert image.dtype == torch.float32 and torch.equal(image[1], torch.from_numpy(full["image"]))
    for key in ("obj_rank", "obj_bbox_2d", "intrinsics"):
        assert np.array_equal(compact[key], full[key])
