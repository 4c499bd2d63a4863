"""`hybrid-vio train`: train the network on sequences of a KITTI-layout folder (real or synthetic)."""
from __future__ import annotations

from hybrid_vio.devices import add_device_argument
from hybrid_vio.resources import user_config
from hybrid_vio.threads import add_threads_argument


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train the EMA-VIO network",
        description="ADAM with warm-up + cosine learning rate; validation t_rel each epoch chooses "
                    "checkpoints/best.pt; checkpoints/last.pt every N steps; metrics.csv. Data-parallel with "
                    "`torchrun --nproc_per_node N -m hybrid_vio train ...` (one GPU per process, or CPU processes).")
    p.add_argument("--config", required=True, type=user_config, help="training config YAML (configs/train/...)")
    p.add_argument("--data", required=True, help="KITTI-layout folder with the train and validation sequences")
    p.add_argument("--val-data", default=None, help="folder of the validation sequences (default: --data)")
    p.add_argument("--out", required=True, help="run folder (checkpoints, metrics.csv, config.yaml)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from checkpoints/last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_threads_argument(p)
    add_device_argument(p)
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="stop once the run has made N optimizer steps, with checkpoints/last.pt (a smoke run; "
                        "--resume continues it)")
    p.set_defaults(func=run)


def run(args) -> int:
    from hybrid_vio.training import train
    row = train(args.config, args.data, args.out, resume=args.resume, show_progress=not args.no_progress,
                val_data=args.val_data, device=args.device, max_steps=args.max_steps)
    if "stopped_at_step" in row:
        print(f"stopped after step {row['stopped_at_step']} (--max-steps); checkpoint {args.out}/checkpoints/last.pt")
    elif row:
        print(f"done: epoch {row['epoch']}, loss {row['loss']:.4f}, validation t_rel {row['val_t_rel_pct']:.2f} %, "
              f"r_rel {row['val_r_rel_deg_per_100m']:.2f} deg/100 m; checkpoints in {args.out}/checkpoints")
    return 0
