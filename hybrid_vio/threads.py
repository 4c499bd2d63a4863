"""How many CPU threads the computing libraries use: torch (intra- and inter-op), OpenCV and BLAS.

Left alone, torch, OpenCV and OpenBLAS each start a thread per core in every process: with a busy neighbour on the
same cores those threads wait on each other (spinning in OpenMP barriers) and the speed collapses (README,
"Threads"). `--threads N` sets all of them; the default is `default_threads()`:
- HYBRID_VIO_THREADS when set (a machine-wide choice, e.g. for CI or the test suite), else OMP_NUM_THREADS when
  set (the usual knob; torchrun sets it to 1 for its processes),
- else the physical cores this process may run on (hyper-threads of one core count once),
- divided by the processes started side by side, at least 1: torchrun's LOCAL_WORLD_SIZE processes share the
  machine's cores; `generate --jobs` workers and DataLoader workers use 1 thread each (`limit_worker_threads`).

BLAS: with threadpoolctl installed its pools are limited at run time; without it the usual environment variables
are set, which OpenBLAS / MKL read when numpy loads (the CLI sets them before any command imports numpy).
OMP_WAIT_POLICY=PASSIVE (unless set already): OpenMP threads that wait for each other sleep instead of spinning,
which on a busy machine keeps the threads of one parallel region from burning the cores the others need (README,
"Threads", has the figures of `python benchmarks/pipeline.py --threads-study`).
"""
from __future__ import annotations

import contextlib
import os
import sys

from hybrid_vio.io_utils import ascii_digits

THREADS_ENV = "HYBRID_VIO_THREADS"
OMP_AT_START = os.environ.get("OMP_NUM_THREADS")  # the user's (or torchrun's) value, before set_env_threads
ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
            "NUMEXPR_NUM_THREADS")


def available_cpus() -> list[int]:
    """The logical CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def physical_cores() -> int:
    """Physical cores among the CPUs this process may run on (Linux sysfs topology; else the logical count)."""
    cpus = available_cpus()
    cores = set()
    for cpu in cpus:
        try:
            with open(f"/sys/devices/system/cpu/cpu{cpu}/topology/thread_siblings_list") as handle:
                cores.add(handle.read().strip())
        except OSError:
            return len(cpus)
    return max(1, len(cores))


def parallel_processes() -> int:
    """Processes of this job that share the machine: torchrun's LOCAL_WORLD_SIZE, else 1."""
    try:
        return max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    except ValueError:
        return 1


def default_threads() -> int:
    for value in (os.environ.get(THREADS_ENV), OMP_AT_START):
        value = (value or "").strip()
        if ascii_digits(value) and int(value) >= 1:
            return int(value)
    return max(1, physical_cores() // parallel_processes())


def add_threads_argument(parser, torch: bool = True, default: int | None = None) -> None:
    """The `--threads N` option of a command that computes (the CLI applies it before the command runs; torch:
    whether the command uses torch, which is then imported to set its threads). default: the count without
    --threads (None: `default_threads()`; a benchmark whose timings must compare on a busy machine takes 1, and
    gives the same default to `early_threads_from_argv`)."""
    parser.set_defaults(threads_torch=torch)
    where = str(default) if default is not None else (
        f"${THREADS_ENV}, else $OMP_NUM_THREADS, else physical cores / parallel processes; here {default_threads()}")
    parser.add_argument("--threads", type=int, default=default, metavar="N",
                        help=f"CPU threads for torch, OpenCV and BLAS (default: {where})")


def set_env_threads(n: int) -> None:
    """The environment variables BLAS and OpenMP read when they load (no effect on libraries already loaded)."""
    for var in ENV_VARS:
        os.environ[var] = str(n)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def set_threads(n: int | None = None, torch: bool = True) -> int:
    """Use n threads (default `default_threads()`) in torch (if torch=True or already imported), OpenCV and BLAS.
    Returns n."""
    from hybrid_vio.errors import HybridVioError
    if n is None:
        n = default_threads()
    if n < 1:
        raise HybridVioError(f"--threads must be at least 1, got {n}")
    set_env_threads(n)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=n)
    except ImportError:
        pass
    try:
        import cv2
        cv2.setNumThreads(n)
    except ImportError:
        pass
    if torch or "torch" in sys.modules:
        import torch as _torch
        _torch.set_num_threads(n)
        try:  # only possible before torch's first inter-op parallel work
            _torch.set_num_interop_threads(n)
        except RuntimeError:
            pass
    return n


def parse_args_setting_threads(parser, argv=None):
    """parser.parse_args(argv), then `set_threads(args.threads)` with a bad count (--threads 0) as a usage error
    (one line, exit 2): the start of a benchmark script that took `add_threads_argument`."""
    from hybrid_vio.errors import HybridVioError
    args = parser.parse_args(argv)
    try:
        set_threads(args.threads, torch=getattr(args, "threads_torch", True))
    except HybridVioError as err:
        parser.error(str(err))
    return args


@contextlib.contextmanager
def one_thread_environment():
    """The environment of worker processes started inside: 1 thread for BLAS / OpenMP from their start."""
    saved = {var: os.environ.get(var) for var in ENV_VARS}
    set_env_threads(1)
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value


def limit_worker_threads() -> None:
    """In a worker process of a pool (generate --jobs, DataLoader): one thread per library."""
    set_threads(1, torch=False)


def early_threads_from_argv(argv: list[str], default: int | None = None) -> None:
    """Set the BLAS/OpenMP environment variables from `--threads N` (or the default: `default`, else
    `default_threads()`) before numpy is imported.

    Only for commands that take --threads; argparse validates the value later. As argparse, it takes `--threads`
    by a prefix from `--th` on (`--thr 2`, `--thread=2`)."""
    n = None
    for i, arg in enumerate(argv):
        name, given, value = arg.partition("=")
        if len(name) < 4 or not "--threads".startswith(name):
            continue
        if not given:
            if i + 1 == len(argv):
                continue
            value = argv[i + 1]
        try:
            n = int(value)
        except ValueError:
            return
    if n is not None and n < 1:
        return
    if "numpy" not in sys.modules:
        set_env_threads(n or default or default_threads())
