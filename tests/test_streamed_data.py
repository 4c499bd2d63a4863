"""Streamed training data (`hybrid_vio.train_data`): windows read from disk equal windows held in memory, workers and
DDP shares change nothing, augmentation is a function of (seed, epoch, window id), unreadable files are named."""
import logging

import numpy as np
import pytest
import torch
import yaml

from hybrid_vio.config import from_dict
from hybrid_vio.errors import HybridVioError
from hybrid_vio.train_data import (Blinding, ChunkSampler, WindowDataset, blind_windows, epoch_batches,
                                   make_loader, next_batch, window_rng)
from hybrid_vio.training import load_sequences
from network.config import ModelConfig
from test_training import TINY_MODEL, write_dataset

SEQ_LEN = 3


def model_cfg(channels: int) -> ModelConfig:
    cfg = yaml.safe_load(TINY_MODEL)
    cfg["visual"]["image_channels"] = channels
    return from_dict(cfg, ModelConfig)


def datasets(root, channels, augmentations=(), modes=("memory", "none")):
    """WindowDatasets of sequences 00 and 01, one per image cache mode (default: in memory, streamed)."""
    cfg = model_cfg(channels)
    out = []
    for cache in modes:
        arrays = [a for _, a in load_sequences(root, ["00", "01"], cfg, cache=cache,
                                               cache_dir=root / "prepared")]
        out.append(WindowDataset(arrays, SEQ_LEN, 1, seed=7, augmentations=augmentations))
    return out


@pytest.fixture(scope="module", params=[1, 3], ids=["grey", "colour"])
def data(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"data{request.param}")
    write_dataset(root, n=20, channels=request.param)
    return root, request.param


def test_streamed_windows_equal_cached_ones_with_blinding(data):
    root, channels = data
    cached, streamed, disk = datasets(root, channels, (Blinding(0.5),), modes=("memory", "none", "disk"))
    assert len(cached) == len(streamed) == len(disk) == 2 * (20 - SEQ_LEN)
    blinded = 0
    for epoch in (2, 2, 3):  # the disk cache is written in the first pass and read in the others
        for window_id in range(len(cached)):
            a, b, c = cached[(epoch, window_id)], streamed[(epoch, window_id)], disk[(epoch, window_id)]
            assert a.images.shape == (SEQ_LEN + 1, channels, 32, 64) and a.images.dtype == np.float32
            for x, y, z in zip((a.images, a.imu, a.targets), (b.images, b.imu, b.targets), (c.images, c.imu,
                                                                                            c.targets)):
                assert np.array_equal(x, y) and np.array_equal(x, z)
            blinded += not np.array_equal(a.images, cached.window(window_id).images)
    assert 0.3 * 3 * len(cached) < blinded < 0.7 * 3 * len(cached)
    assert len(list((root / "prepared").glob("*.npy"))) == 2 * 20  # one file per frame


def test_the_disk_cache_follows_its_source(tmp_path):
    """A source file that changes is prepared again, never served stale from the cache."""
    root = tmp_path / "data"
    write_dataset(root, n=20)
    (disk,) = datasets(root, 1, modes=("disk",))
    before = disk.window(0).images.copy()
    path = root / "sequences" / "00" / "image_0" / "000001.png"
    import cv2
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(path), 255 - image)
    (again,) = datasets(root, 1, modes=("disk",))
    after = again.window(0).images
    assert np.array_equal(after[0], before[0]) and np.allclose(after[1], 1.0 - before[1])


def test_dataset_blinding_is_the_batch_blinding_of_before(data):
    """Per-window blinding in the Dataset draws exactly what the batch function drew (same windows, same frames)."""
    root, channels = data
    plain, _ = datasets(root, channels)
    blinded, _ = datasets(root, channels, (Blinding(0.4),))
    ids = np.arange(len(plain))
    batch = torch.from_numpy(np.stack([plain.window(i).images for i in ids]))
    expected = blind_windows(batch.clone(), ids, 0.4, seed=7, epoch=5)
    assert torch.equal(torch.from_numpy(np.stack([blinded[(5, i)].images for i in ids])), expected)


def test_augmentations_draw_from_seed_epoch_window_and_their_own_tag(data):
    root, channels = data

    class Recorder:
        tag = 0x5EED

        def __call__(self, window, rng):
            return type(window)(window.images + float(rng.random()), window.imu, window.targets)

    _, ds = datasets(root, channels, (Recorder(),))
    first = ds[(3, 4)].images - ds.window(4).images
    np.testing.assert_allclose(first, window_rng(7, 3, 4, 0x5EED).random(), rtol=1e-6)
    assert np.array_equal(ds[(3, 4)].images, ds[(3, 4)].images)
    assert not np.array_equal(ds[(4, 4)].images, ds[(3, 4)].images)


def test_workers_and_process_shares_give_the_same_batches(data):
    root, channels = data
    _, ds = datasets(root, channels, (Blinding(0.3),))
    batches = epoch_batches(len(ds), 8, seed=7, epoch=1, max_steps=0)

    def read(num_workers, rank=0, world=1, micro=1, start=0):
        sampler = ChunkSampler(rank, world, micro)
        sampler.set_epoch(1, batches, start)
        chunks = iter(make_loader(ds, sampler, num_workers, pin_memory=False))
        return [next_batch(chunks) for _ in range(len(sampler))]

    one = read(0)
    assert len(one) == len(batches) == 4
    for a, b in zip(one, read(2)):  # two worker processes
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    for step, expected in enumerate(one):  # 2 processes x 2 micro-batches: the same windows, split 4 ways
        parts = [read(0, rank, 2, 2)[2 * step + c] for rank in (0, 1) for c in (0, 1)]
        ids = batches[step]
        order = np.concatenate([ids[rank::2][c::2] for rank in (0, 1) for c in (0, 1)])
        position = {w: i for i, w in enumerate(ids)}
        got = torch.cat([p.images for p in parts])
        assert torch.equal(got, expected.images[[position[w] for w in order]])
    resumed = read(0, start=2)  # resume at step 2: the same last two batches
    assert all(torch.equal(x, y) for a, b in zip(one[2:], resumed) for x, y in zip(a, b))


def test_unreadable_images_are_named(tmp_path, caplog):
    root = tmp_path / "data"
    write_dataset(root, n=20)
    folder = root / "sequences" / "00" / "image_0"
    cut = folder / "000005.png"
    cut.write_bytes(cut.read_bytes()[:100])  # cut short: known when the set is indexed, like a dropped frame
    with caplog.at_level(logging.WARNING):
        cached, streamed = datasets(root, 1)
    assert sum("000005.png" in r.getMessage() for r in caplog.records) == 2  # once per loading mode
    assert len(streamed) == len(cached) == 2 * (20 - SEQ_LEN) - (SEQ_LEN + 1)
    garbage = folder / "000010.png"  # broken after indexing: an error naming the file when its window is read
    garbage.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 200 + b"\0\0\0\0IEND\xaeB`\x82")
    sampler = ChunkSampler()
    window_ids = [j for j, (i, s) in enumerate(streamed.index) if i == 0 and s <= 10 <= s + SEQ_LEN]
    sampler.set_epoch(0, [np.array(window_ids[:1])])
    with pytest.raises(HybridVioError, match=r"000010.png, frame 10: image cannot be decoded") as err:
        next_batch(iter(make_loader(streamed, sampler, 0, pin_memory=False)))
    assert "\n" not in str(err.value)
