"""What a training config costs on GPUs: an estimate from the network's MAC count, with what can be measured on this
machine measured (the CPU's training throughput, the cost of reading one KITTI-size colour PNG).

- FLOPs per training window: 2 x 3 x the forward MACs of one window (`network.stats.model_stats` on the meta
  device, visual encoder included), by the usual rule that a backward pass costs two forward passes.
- Windows per epoch: per training sequence, its frames (poses/NN.txt of --kitti) minus seq_len, divided by the
  window stride (every pair usable; the IMU gaps prepare-kitti finds remove a few).
- Measured here: training windows/s of the model on this CPU (median of --iters steps of --batch random windows,
  after a warm-up step); ms to read and resize one 1241x376 colour PNG (a seeded camera-like image: smooth
  structure plus sensor noise, whose PNG is about as large as a KITTI odometry image_2 file, ~0.75 MB), and ms to
  read its prepared array back from the "disk" image cache.
- GPU hours at the sustained rates of --tflops (TFLOP/s a GPU actually achieves on this network: an assumption,
  printed as such), and the data loader's bound: num_workers processes per GPU, each reading seq_len + 1 images
  per window (decoded in the first epoch, from the cache after it).

    python benchmarks/gpu_cost.py [--config configs/train/kitti_paper.yaml] [--kitti ../shared/data/kitti]
                                  [--tflops 25 50 100 200] [--iters 2] [--batch 2] [--threads N]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from hybrid_vio.config import load_config  # noqa: E402
from hybrid_vio.sequence import read_rgb  # noqa: E402
from hybrid_vio.training import TrainConfig, resolve_model_config  # noqa: E402
from hybrid_vio.windows import prepare_image  # noqa: E402
from network.loss import vio_loss  # noqa: E402
from network.model import VioNet  # noqa: E402
from network.stats import model_stats  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def cpu_windows_per_s(cfg, iters: int, batch: int) -> float:
    torch.manual_seed(0)
    model = VioNet(cfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    v, S = cfg.visual, cfg.seq_len
    images = torch.rand(batch, S + 1, v.image_channels, v.image_height, v.image_width)
    imu = torch.randn(batch, S, cfg.inertial.n_imu, 6)
    gt = 0.01 * torch.randn(batch, S, 6)
    times = []
    for i in range(iters + 1):
        start = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        vio_loss(*model(images, imu), gt, cfg.loss)["total"].backward()
        opt.step()
        if i:  # the first step warms up
            times.append(time.perf_counter() - start)
    return batch / statistics.median(times)


def decode_ms(cfg, repeats: int = 20) -> tuple[float, float, int]:
    """(ms to read + convert + resize one 1241x376 colour PNG to the network's input, ms to read that input back
    from an .npy file, the PNG's size in bytes)."""
    rng = np.random.default_rng(0)
    image = np.zeros((376, 1241, 3))
    for cells, weight in ((8, 60.0), (32, 30.0), (128, 15.0)):
        coarse = rng.normal(0, 1, (cells * 376 // 1241 + 2, cells, 3))
        image += weight * cv2.resize(coarse, (1241, 376), interpolation=cv2.INTER_CUBIC)
    image = np.clip(image + 110 + rng.normal(0, 3, image.shape), 0, 255).astype(np.uint8)
    v = cfg.visual
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "000000.png"
        cv2.imwrite(str(path), image)
        times, cached = [], []
        for _ in range(repeats):
            start = time.perf_counter()
            prepared = prepare_image(read_rgb(path), v.image_height, v.image_width, v.image_channels)
            times.append(time.perf_counter() - start)
        np.save(Path(tmp) / "prepared.npy", prepared)
        for _ in range(repeats):
            start = time.perf_counter()
            np.load(Path(tmp) / "prepared.npy")
            cached.append(time.perf_counter() - start)
        return 1e3 * statistics.median(times), 1e3 * statistics.median(cached), path.stat().st_size


def main(argv=None) -> None:
    from hybrid_vio.cli import positive_int
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "train" / "kitti_paper.yaml")
    parser.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti",
                        help="folder with poses/NN.txt of the training sequences (frame counts)")
    parser.add_argument("--tflops", nargs="+", type=float, default=[25, 50, 100, 200],
                        help="sustained TFLOP/s of a GPU on this network (assumed)")
    parser.add_argument("--iters", type=positive_int, default=2, help="timed CPU training steps")
    parser.add_argument("--batch", type=positive_int, default=2, help="windows per CPU training step")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    cv2.setNumThreads(0)
    train = load_config(args.config, TrainConfig)
    cfg, _ = resolve_model_config(args.config, train)
    stats = model_stats(cfg, device="meta")
    flops_window = 2 * 3 * stats["macs_total"]
    from hybrid_vio.errors import HybridVioError
    missing = [s for s in train.train_seqs if not (args.kitti / "poses" / f"{s}.txt").is_file()]
    if missing:
        raise HybridVioError(f"no poses/{missing[0]}.txt here (the training sequences' frame counts)", path=args.kitti)
    frames = {s: sum(1 for _ in open(args.kitti / "poses" / f"{s}.txt")) for s in train.train_seqs}
    windows = sum((n - cfg.seq_len) // train.window_stride for n in frames.values())
    total_flops = flops_window * windows * train.epochs
    print(f"{args.config.name}: model {cfg.name}, {stats['params_total'] / 1e6:.2f} M parameters, "
          f"{stats['macs_total'] / 1e9:.2f} GMAC per window of {cfg.seq_len} pairs (visual encoder included)")
    print(f"training FLOPs per window (2 x 3 x MACs): {flops_window / 1e9:.1f} GFLOP; {windows} windows per epoch "
          f"({sum(frames.values())} frames of {' '.join(frames)}), {train.epochs} epochs: "
          f"{total_flops / 1e15:.0f} PFLOP")
    rate = cpu_windows_per_s(cfg, args.iters, args.batch)
    print(f"measured here, {torch.get_num_threads()} CPU threads: {rate:.2f} training windows/s = "
          f"{rate * flops_window / 1e9:.0f} GFLOP/s; the whole run would take {windows * train.epochs / rate / 86400:.0f} "
          f"days on this CPU")
    ms, cached_ms, size = decode_ms(cfg)
    workers = max(train.num_workers, 1)
    for what, per_frame in (("read + resize one 1241x376 colour PNG", ms), ("read a prepared frame from the disk "
                                                                            "cache", cached_ms)):
        rate = workers / ((cfg.seq_len + 1) * per_frame / 1e3)
        print(f"measured here: {per_frame:.2f} ms to {what}; {workers} workers deliver at most {rate:.0f} windows/s "
              f"at this CPU's speed per core ({windows / rate / 60:.1f} min per epoch)")
    print(f"  (the PNG: {size / 1e6:.2f} MB)")
    print("estimate, GPU compute only (assumed sustained TFLOP/s -> hours for the run):")
    for tflops in args.tflops:
        hours = total_flops / (tflops * 1e12) / 3600
        print(f"  {tflops:6.0f} TFLOP/s: {hours:6.1f} GPU-hours, {windows * train.epochs / (hours * 3600):6.0f} "
              f"windows/s to feed")


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("gpu_cost.py", main))
