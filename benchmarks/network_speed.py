"""Network speed on this machine's CPU: training samples/s and inference ms per frame pair, both scales.

Each EMA-VIO config is measured next to its all-LSTM (VINet-like) baseline of the same scale in the same run:
    configs/model/ema_vio_cpu.yaml   vs configs/model/ablation_1_vio.yaml   (CPU scale)
    configs/model/ema_vio_paper.yaml vs configs/model/vinet_paper.yaml      (paper scale; few iterations)
Training: one Adam step (forward, L_total, backward, update) on a batch of random windows of seq_len pairs;
a sample is one window. Inference: eval-mode forward of one window (batch 1), no_grad, time / seq_len; and the
same without the visual encoder (its features computed once beforehand), the part the paper's efficiency table
compares.
Each figure is the median over the timed iterations after one warm-up iteration.

    python benchmarks/network_speed.py [--scale cpu|paper|both] [--iters N] [--paper-iters N] [--batch B] [--threads T]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

if __name__ == "__main__":  # OpenMP and BLAS read their settings once, when they load: set them from --threads first
    from hybrid_vio.threads import early_threads_from_argv
    early_threads_from_argv(sys.argv[1:])

import torch  # noqa: E402

from hybrid_vio.config import load_config  # noqa: E402
from hybrid_vio.resources import configs_dir  # noqa: E402
from network.config import ModelConfig  # noqa: E402
from network.loss import vio_loss  # noqa: E402
from network.model import VioNet  # noqa: E402
from network.visual_encoder import stack_pairs  # noqa: E402

CONFIGS = configs_dir() / "model"
PAIRS = {"cpu": [("ablation_1_vio", "baseline"), ("ema_vio_cpu", "EMA-VIO")],
         "paper": [("vinet_paper", "baseline"), ("ema_vio_paper", "EMA-VIO")]}


def _window(cfg: ModelConfig, batch: int, gen: torch.Generator):
    v, S = cfg.visual, cfg.seq_len
    images = torch.rand(batch, S + 1, v.image_channels, v.image_height, v.image_width, generator=gen)
    imu = torch.randn(batch, S, cfg.inertial.n_imu, 6, generator=gen)
    gt = 0.01 * torch.randn(batch, S, 6, generator=gen)
    return images, imu, gt


def _median_time(fn, iters: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench(cfg: ModelConfig, iters: int, batch: int) -> dict:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    model = VioNet(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    images, imu, gt = _window(cfg, batch, gen)

    def train_step():
        opt.zero_grad(set_to_none=True)
        vio_loss(*model(images, imu), gt, cfg.loss)["total"].backward()
        opt.step()

    model.train()
    t_train = _median_time(train_step, iters)
    model.eval()
    one = (images[:1], imu[:1])

    def infer():
        with torch.no_grad():
            model(*one)

    t_infer = _median_time(infer, iters)

    # the blocks the paper compares (visual encoder excluded): inertial encoder, fusion, regressor
    S, n_imu = cfg.seq_len, cfg.inertial.n_imu
    with torch.no_grad():
        f_v = model.visual_encoder(stack_pairs(images[:1])).reshape(1, S, -1)

    def infer_excl_visual():
        with torch.no_grad():
            f_i = model.inertial_encoder(imu[:1].reshape(S, n_imu, 6)).reshape(1, S, -1)
            model.pose_regressor(model.fusion(torch.cat([f_v, f_i], dim=-1)))

    t_rest = _median_time(infer_excl_visual, max(50, iters))
    return {"train_samples_s": batch / t_train, "infer_ms_per_pair": 1e3 * t_infer / S,
            "infer_excl_visual_ms_per_pair": 1e3 * t_rest / S}


def main(argv=None) -> None:
    from hybrid_vio.cli import positive_int
    from hybrid_vio.threads import add_threads_argument, parse_args_setting_threads
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", choices=["cpu", "paper", "both"], default="both")
    parser.add_argument("--iters", type=positive_int, default=10, help="timed iterations at CPU scale")
    parser.add_argument("--paper-iters", type=positive_int, default=2, help="timed iterations at paper scale")
    parser.add_argument("--batch", type=positive_int, default=8, help="training batch (windows) at CPU scale")
    parser.add_argument("--paper-batch", type=positive_int, default=2, help="training batch (windows) at paper scale")
    add_threads_argument(parser)
    args = parse_args_setting_threads(parser, argv)
    scales = ["cpu", "paper"] if args.scale == "both" else [args.scale]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, training batch {args.batch} (CPU scale), "
          f"{args.paper_batch} (paper scale)")
    print(f"{'config':<16}{'role':<10}{'images':>12}{'S':>3}{'train samples/s':>17}{'infer ms/pair':>15}"
          f"{'excl visual ms/pair':>21}{'speed-up excl visual':>22}")
    for scale in scales:
        iters = args.iters if scale == "cpu" else args.paper_iters
        base = None
        for name, role in PAIRS[scale]:
            cfg = load_config(CONFIGS / f"{name}.yaml", ModelConfig)
            r = bench(cfg, iters, args.batch if scale == "cpu" else args.paper_batch)
            v = cfg.visual
            base = base or r
            rel = f"{base['infer_excl_visual_ms_per_pair'] / r['infer_excl_visual_ms_per_pair']:.2f}x"
            print(f"{name:<16}{role:<10}{f'{v.image_channels}x{v.image_height}x{v.image_width}':>12}"
                  f"{cfg.seq_len:>3}{r['train_samples_s']:>17.2f}{r['infer_ms_per_pair']:>15.2f}"
                  f"{r['infer_excl_visual_ms_per_pair']:>21.3f}{rel:>22}", flush=True)
    print("speed-up excl visual: inference of inertial encoder + fusion + regressor, all-LSTM baseline of the same "
          "scale / this config (>1 = faster)")


if __name__ == "__main__":
    from hybrid_vio.cli import exit_code
    sys.exit(exit_code("network_speed.py", main))
