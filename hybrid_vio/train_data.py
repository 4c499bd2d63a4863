"""Training windows through `torch.utils.data`: a Dataset of windows, per-window augmentation, a batch sampler that
gives each process its share of each global batch, and the DataLoader with worker processes.

A window is seq_len frame pairs (seq_len + 1 images) of one sequence whose pairs are all usable. The Dataset is
indexed by (epoch, window id): what a window looks like, augmentation included, depends on nothing else, so a run
that is resumed, split over DDP processes or into micro-batches, or read by any number of workers sees exactly the
same windows. Images come from `SequenceArrays`: in memory (`image_cache`) or read from disk per window
(`LazyImages`), so that memory does not grow with the dataset.

Augmentation hook: `WindowDataset(augmentations=[...])` applies each augmentation, in order, to every window it
returns: `augmentation(window, rng) -> window`, with rng = `window_rng(seed, epoch, window_id, augmentation.tag)`
(its own stream per augmentation: adding one does not change the draws of another). `Blinding` is the first; the
functions of `hybrid_vio.augment` work on the same numpy arrays. Augmentation runs in the worker processes.

Hold-outs (`BlockHoldout`): blocks of each training sequence chosen by frame number alone, so that a trajectory
rendered in several worlds has the same motion held out in every world. A variance hold-out's windows train only the
covariance head (`network.loss.vio_loss`'s variance_only), never the means; a calibration hold-out's windows train
nothing, and the variance scale is fitted on them after training (`training.fit_variance_scale`).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from hybrid_vio.errors import HybridVioError
from hybrid_vio.windows import SequenceArrays


@dataclass(frozen=True)
class Window:
    """One training window, numpy arrays: images (S+1, C, H, W) float32 in [0, 1], imu (S, n_imu, 6) float32
    [accel m/s^2, gyro rad/s] in the IMU frame, targets (S, 6) float32 pose 6-vectors of T_ck_ck+1. Augmentations
    return new arrays (the images of an in-memory cache are views until then)."""

    images: np.ndarray
    imu: np.ndarray
    targets: np.ndarray
    variance_only: bool = False
    """A window of a variance hold-out's block (`BlockHoldout.split`): its errors train the variances only."""


@dataclass(frozen=True)
class BlockHoldout:
    """Every round(1 / share)-th block of block_frames frames of a sequence is held out (the middle block of each
    period, so a short sequence keeps its start); share 0: nothing held out."""

    share: float = 0.0
    block_frames: int = 200

    def pair_blocks(self, n_pairs: int) -> np.ndarray:
        """(n_pairs,) bool: pair k (frames k, k+1) lies in a held-out block."""
        if self.share <= 0.0:
            return np.zeros(n_pairs, bool)
        period = max(1, round(1.0 / self.share))
        block = np.arange(n_pairs) // self.block_frames
        return block % period == period // 2

    def block_spans(self, n_pairs: int) -> list[tuple[int, int]]:
        """The held-out blocks as pair ranges [first, end): pairs first..end-1, frames first..end."""
        held = np.flatnonzero(self.pair_blocks(n_pairs))
        if held.size == 0:
            return []
        runs = np.split(held, np.flatnonzero(np.diff(held) > 1) + 1)
        return [(int(r[0]), int(r[-1]) + 1) for r in runs]

    def split(self, starts: np.ndarray, n_pairs: int, seq_len: int) -> tuple[np.ndarray, np.ndarray]:
        """Window starts (K,) -> (kept starts, their variance_only flags): a window wholly in a held-out block is
        variance-only, one wholly outside trains both, one across a block's edge is dropped (it would show the
        means part of a held-out block)."""
        held = self.pair_blocks(n_pairs).astype(int)
        inside = np.convolve(held, np.ones(seq_len, int), mode="valid")[starts]
        keep = (inside == 0) | (inside == seq_len)
        return starts[keep], inside[keep] == seq_len

    def outside(self, starts: np.ndarray, n_pairs: int, seq_len: int) -> np.ndarray:
        """The window starts (K,) of those windows with no pair in a held-out block."""
        held = self.pair_blocks(n_pairs).astype(int)
        return starts[np.convolve(held, np.ones(seq_len, int), mode="valid")[starts] == 0]

    def blocks_only(self, arrays: SequenceArrays) -> SequenceArrays:
        """The sequence with every pair outside the held-out blocks marked unusable: streamed
        (`inference.predict_pairs`), each block starts with an empty window, as a sequence of its own."""
        return replace(arrays, pair_ok=arrays.pair_ok & self.pair_blocks(len(arrays.pair_ok)))


class Augmentation(Protocol):
    """Changes a window; draws only from rng. `tag` (an int) names its random stream."""

    tag: int

    def __call__(self, window: Window, rng: np.random.Generator) -> Window: ...


def window_rng(seed: int, epoch: int, window_id: int, tag: int) -> np.random.Generator:
    return np.random.default_rng([seed, epoch, int(window_id), tag])


@dataclass(frozen=True)
class Blinding:
    """With `probability`, a run of 1..S+1 consecutive frames of the window becomes black, or is overexposed (gain
    4-10, clipped at 1); targets unchanged: the network learns that such frames carry no motion."""

    probability: float
    tag: int = 0xB1

    def __call__(self, window: Window, rng: np.random.Generator) -> Window:
        if rng.random() >= self.probability:
            return window
        images = np.array(window.images, dtype=np.float32)
        n = images.shape[0]
        length = int(rng.integers(1, n + 1))
        start = int(rng.integers(0, n - length + 1))
        run = images[start:start + length]
        if rng.random() < 0.5:
            run[...] = 0.0
        else:
            np.minimum(run * np.float32(rng.uniform(4.0, 10.0)), np.float32(1.0), out=run)
        return replace(window, images=images)


def blind_windows(images: torch.Tensor, ids: np.ndarray, probability: float, seed: int, epoch: int) -> torch.Tensor:
    """`Blinding` of a batch, in place: images (B, S+1, C, H, W) of the windows ids (B,) in epoch `epoch`."""
    if probability <= 0.0:
        return images
    blinding = Blinding(probability)
    for b, window_id in enumerate(ids):
        window = Window(images[b].numpy(), np.empty(0), np.empty(0))
        images[b] = torch.from_numpy(blinding(window, window_rng(seed, epoch, window_id, blinding.tag)).images)
    return images


class WindowDataset(Dataset):
    """All training windows of several sequences. `dataset[(epoch, window_id)]` -> the augmented `Window`."""

    def __init__(self, arrays: list[SequenceArrays], seq_len: int, stride: int, seed: int = 0,
                 augmentations: tuple[Augmentation, ...] = (), holdout: BlockHoldout = BlockHoldout(),
                 excluded: BlockHoldout = BlockHoldout()):
        """holdout: the variance hold-out (its windows are variance-only); excluded: the calibration hold-out (its
        windows are left out)."""
        self.arrays = arrays
        self.seq_len = seq_len
        self.seed = seed
        self.augmentations = tuple(augmentations)
        self.index, self.variance_only = [], []
        for i, a in enumerate(arrays):
            starts = excluded.outside(a.window_starts(seq_len, stride), len(a.pair_ok), seq_len)
            starts, flags = holdout.split(starts, len(a.pair_ok), seq_len)
            self.index += [(i, int(s)) for s in starts]
            self.variance_only += flags.tolist()
        if not self.index:
            raise HybridVioError(f"no training window of {seq_len} usable frame pairs in "
                                 f"{', '.join(a.name for a in arrays)}")

    def __len__(self) -> int:
        return len(self.index)

    def window(self, window_id: int) -> Window:
        """The window as recorded, before augmentation."""
        i, start = self.index[window_id]
        return Window(*self.arrays[i].window(start, self.seq_len), variance_only=self.variance_only[window_id])

    def __getitem__(self, key: tuple[int, int]) -> Window:
        epoch, window_id = key
        window = self.window(window_id)
        for augmentation in self.augmentations:
            window = augmentation(window, window_rng(self.seed, epoch, window_id, augmentation.tag))
        return window


def epoch_batches(n_windows: int, batch_size: int, seed: int, epoch: int, max_steps: int) -> list[np.ndarray]:
    """The global batches of an epoch: a permutation drawn from (seed, epoch), incomplete last batch dropped."""
    order = np.random.default_rng([seed, epoch]).permutation(n_windows)
    steps = n_windows // batch_size
    if max_steps:
        steps = min(steps, max_steps)
    return [order[i * batch_size:(i + 1) * batch_size] for i in range(steps)]


class ChunkSampler:
    """Batch sampler: for each step of an epoch from `start_step` on, this process's micro-batch chunks
    batch[rank::world][c::micro_batches], c = 0 .. micro_batches - 1, each a list of (epoch, window id).

    `set_epoch` before each `iter(loader)`: the sampler runs in the training process and hands the workers
    their windows."""

    def __init__(self, rank: int = 0, world: int = 1, micro_batches: int = 1):
        self.rank, self.world, self.micro_batches = rank, world, micro_batches
        self.epoch, self.batches, self.start_step = 0, [], 0

    def set_epoch(self, epoch: int, batches: list[np.ndarray], start_step: int = 0) -> None:
        self.epoch, self.batches, self.start_step = epoch, batches, start_step

    def chunks(self, step: int) -> list[np.ndarray]:
        share = self.batches[step][self.rank::self.world]
        return [share[c::self.micro_batches] for c in range(self.micro_batches)]

    def __iter__(self):
        for step in range(self.start_step, len(self.batches)):
            for chunk in self.chunks(step):
                yield [(self.epoch, int(w)) for w in chunk]

    def __len__(self) -> int:
        return (len(self.batches) - self.start_step) * self.micro_batches


class Batch(NamedTuple):
    """images (B, S+1, C, H, W), imu (B, S, n_imu, 6), targets (B, S, 6), float32; variance_only (B,) bool."""

    images: torch.Tensor
    imu: torch.Tensor
    targets: torch.Tensor
    variance_only: torch.Tensor

    def to(self, device: torch.device) -> "Batch":
        return Batch(*(t.to(device, non_blocking=True) for t in self))


@dataclass(frozen=True)
class LoadFailure:
    """What a worker hands back instead of a window it could not read (a one-line message, not a traceback)."""

    message: str


class _CatchUserErrors(Dataset):
    def __init__(self, dataset: WindowDataset):
        self.dataset = dataset

    def __getitem__(self, key):
        try:
            return self.dataset[key]
        except HybridVioError as err:
            return LoadFailure(str(err))


def collate_windows(windows: list) -> Batch | LoadFailure:
    for w in windows:
        if isinstance(w, LoadFailure):
            return w
    return Batch(*(torch.from_numpy(np.stack([getattr(w, name) for w in windows]))
                   for name in ("images", "imu", "targets", "variance_only")))


def _one_thread_per_worker(worker_id: int) -> None:
    """Workers decode and resize; with the default thread pools N workers would each start one thread per core."""
    import cv2
    torch.set_num_threads(1)
    cv2.setNumThreads(0)


def make_loader(dataset: WindowDataset, sampler: ChunkSampler, num_workers: int, pin_memory: bool) -> DataLoader:
    """The DataLoader over `dataset` in the order of `sampler`. Its workers start with each `iter(loader)` (an
    epoch, or the rest of one) and stop at its end."""
    return DataLoader(_CatchUserErrors(dataset), batch_sampler=sampler, num_workers=num_workers,
                      collate_fn=collate_windows, pin_memory=pin_memory,
                      worker_init_fn=_one_thread_per_worker if num_workers > 0 else None)


def next_batch(chunks) -> Batch:
    """The next micro-batch of a loader iterator; a window that could not be read stops training with its error."""
    batch = next(chunks)
    if isinstance(batch, LoadFailure):
        raise HybridVioError(batch.message)
    return batch
