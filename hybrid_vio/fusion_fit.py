"""Fitting the fusion noise model of a checkpoint on its validation sequences (`hybrid-vio fit-fusion`, and the last
step of `hybrid-vio train`).

1. The network runs once over each validation sequence, causally, exactly as `run --mode network` does
   (`cache_network_outputs`): its relative pose and variance per frame pair.
2. The fused graph is replayed from these cached outputs under every candidate noise model (`ReplaySource`: seconds
   per sequence instead of minutes), and each candidate is scored on the fused online trajectory: the devkit t_rel
   (%) plus r_rel (deg/100 m), all validation segments pooled as the devkit pools them, plus its step error (%): the
   RMS translation error of its frame-to-frame motion over the mean distance per frame, all validation pairs
   pooled (`metrics.step_error_pct`). Without it a model that gives up the network's forward translation wins on
   drift while its online steps are off by a quarter of the motion on a fast road (docs/experiments.md).
3. The candidates (`candidate_models`): the per-frame calibration (baseline); independent factors inflated by
   (1 + rho) / (1 - rho) per component, rho the lag-1 autocorrelation of the validation errors; a log-spaced grid of
   per-group scales, translation across the optical axis (t_x, t_y) x translation along it (t_z: the network's
   speed error, the large one) x rotation; and the correlated model (an offset state per frame in units of its
   sigma, its share of the variance and its correlation over one frame interval, `rho_dt_s`, fitted to the
   validation errors' autocorrelation function, on a grid of per-group scales). The best score wins among the robust candidates.
4. Robust: each candidate is replayed once more with the validation camera stamps jittered by 10 ms (the fault
   suite's `jitter_timestamps`; the images, and so the cached network outputs, stay: only the IMU intervals move),
   and a candidate whose t_rel there exceeds twice its clean t_rel (the fault suite's `ok` rule) is fragile and
   not chosen (unless every candidate is). The correlated models were the fragile ones: a model that calls most of
   the network's error a slow offset trusts white errors, which timing faults make, far too much.

It never reads a test sequence: a checkpoint records the fingerprints of its validation sequences (the bytes of
their ground truth) when it is trained, and fitting refuses any other sequence. A checkpoint that records none (made
before this existed) gets the given sequences recorded as its validation set, with a warning.

Held-out blocks (`--held-out-blocks`): a network trained with a calibration hold-out (`calibration_holdout_share`)
never fitted the blocks of its training trajectories that the hold-out kept out, so they are validation data too:
motion of every training trajectory next to the one or few validation roads. Each block (one world per trajectory)
is replayed after BLOCK_WARMUP_S of the training frames before it and scored on the block alone. The checkpoint
records the hold-out's training sequences by fingerprint as it records its validation sequences, and fitting refuses
blocks of any other sequence.
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hybrid_vio.errors import HybridVioError
from hybrid_vio.fusion_noise import PER_FRAME, FusionNoiseModel

if TYPE_CHECKING:  # train_data loads torch: imported where it is used
    from hybrid_vio.train_data import BlockHoldout

log = logging.getLogger(__name__)

TRANS_SCALES = (1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1000.0)
ROT_SCALES = (1.0, 10.0, 100.0, 1000.0)
CORRELATED_TRANS_SCALES = (1.0, 3.0, 10.0, 30.0)
CORRELATED_ROT_SCALES = (10.0, 100.0)
ACF_FIT_LAGS = (20, 50, 100)  # frames: the offset process is fitted over lags 1..L, one candidate family per L
CONSISTENCY_LAG_FRAMES = 10
ROBUSTNESS_JITTER_S = 0.010  # the fault suite's 10 ms timestamp jitter
ROBUSTNESS_MAX_RATIO = 2.0  # the fault suite's ok: t_rel within 2x the clean run's
ROBUSTNESS_SEED = 0
SCORE_TERMS = ("t_rel_pct", "r_rel_deg_per_100m", "step_error_pct")  # summed, one point of each alike
BLOCK_WARMUP_S = 20.0
"""The graph (and the network's window) runs this long over the training frames before each held-out block, which is
scored alone: from a cold start on every block the start's transient (no bias estimate yet) would weigh ten times
what it weighs on a whole road, and the fit would choose for starts."""


# ---------------------------------------------------------------- validation sequences and their record
def sequence_fingerprint(data: Path, name: str) -> str:
    """sha256 of the ground truth of a sequence (KITTI layout: poses/NN.txt; EuRoC: the ground-truth csv)."""
    data = Path(data)
    candidates = [data / "poses" / f"{name}.txt", data / "mav0" / "state_groundtruth_estimate0" / "data.csv"]
    for path in candidates:
        if path.is_file():
            return hashlib.sha256(path.read_bytes()).hexdigest()
    raise HybridVioError(f"sequence {name} has no ground truth to fit on (no poses/{name}.txt)", path=data)


def validation_record(data: Path, names) -> dict:
    """What a checkpoint stores about its validation sequences: the folder and each sequence's fingerprint."""
    return {"data": str(data), "sequences": {name: sequence_fingerprint(data, name) for name in names}}


def check_validation(record: dict | None, data: Path, names) -> None:
    """Refuse sequences that are not the recorded validation sequences (by content, not by name or folder)."""
    if not record:
        return
    recorded = set(record["sequences"].values())
    for name in names:
        if sequence_fingerprint(data, name) not in recorded:
            raise HybridVioError(f"sequence {name} is not one of this checkpoint's validation sequences (its ground "
                                 f"truth differs from those recorded at training: {', '.join(record['sequences'])} "
                                 f"of {record['data']}); the fusion model is fitted on validation data only",
                                 path=data)


def holdout_record(data: Path, names, share: float, block_frames: int) -> dict:
    """What a checkpoint stores about its calibration hold-out: the training folder, the fingerprint of one world of
    each training trajectory (the first of names: the one whose blocks the fit replays; every world of a trajectory
    holds the same blocks of the same motion), and the blocks' share and length."""
    from hybrid_vio.synthetic.generate import trajectory_name
    first_world = {}
    for name in names:
        first_world.setdefault(trajectory_name(name), name)
    return {"data": str(data), "share": float(share), "block_frames": int(block_frames),
            "sequences": {name: sequence_fingerprint(data, name) for name in first_world.values()}}


@dataclass(frozen=True)
class HeldOutBlocks:
    """The calibration hold-out's blocks to fit on: one world of each training trajectory (seqs) of data."""

    data: Path
    seqs: tuple[str, ...]
    holdout: BlockHoldout


def held_out_blocks(record: dict | None, data: Path | None = None) -> HeldOutBlocks:
    """The blocks of a checkpoint's recorded calibration hold-out, read from data (default: the recorded folder),
    whose sequences must be the recorded ones (by content)."""
    if not record:
        raise HybridVioError("the checkpoint records no calibration hold-out (it was trained without "
                             "calibration_holdout_share, or before checkpoints recorded it): no held-out blocks to fit on")
    data = Path(data if data is not None else record["data"])
    for name in record["sequences"]:
        if sequence_fingerprint(data, name) != record["sequences"][name]:
            raise HybridVioError(f"sequence {name} of {data} is not the training sequence {name} that this "
                                 f"checkpoint held blocks of (its ground truth differs from the one the checkpoint "
                                 f"records, of {record['data']})", path=data)
    from hybrid_vio.train_data import BlockHoldout
    return HeldOutBlocks(data, tuple(record["sequences"]), BlockHoldout(record["share"], record["block_frames"]))


def holdout_from_train_config(ckpt: dict, config_path: Path, data: Path) -> dict:
    """The calibration hold-out record of a checkpoint trained before checkpoints recorded it, from the train config
    it was trained with: its training sequences whose blocks the checkpoint's variance scale was fitted on (by the
    calibration sets it names), with the config's share and block length."""
    from hybrid_vio.config import load_config
    from hybrid_vio.synthetic.generate import trajectory_name
    from hybrid_vio.training import HOLDOUT_SET_PREFIX, TrainConfig
    cfg = load_config(config_path, TrainConfig)
    if cfg.calibration_holdout_share <= 0:
        raise HybridVioError("holds out no blocks (calibration_holdout_share is 0)", path=config_path)
    named = {n.removeprefix(HOLDOUT_SET_PREFIX) for n in ckpt.get("variance_scale_seqs", ())
             if n.startswith(HOLDOUT_SET_PREFIX)}
    trained = sorted({trajectory_name(n) for n in cfg.train_seqs})
    if not named or named - set(trained):
        raise HybridVioError("the checkpoint's variance scale was not fitted on this config's held-out blocks (it "
                             f"names blocks of {', '.join(sorted(named)) or 'no trajectory'}; train_seqs are worlds of "
                             f"{' '.join(trained)})", path=config_path, key="train_seqs")
    names = [n for n in cfg.train_seqs if trajectory_name(n) in named]
    return holdout_record(data, names, cfg.calibration_holdout_share, cfg.holdout_block_frames)


# ---------------------------------------------------------------- cached network outputs and their replay
@dataclass
class CachedSequence:
    """One validation sequence without images, the graph config that `run` uses on it, and the network's outputs:
    pose6 / var (N-1, 6) [t, psi] of T_ck_ck+1 (NaN where `run` had no measurement). Frames before scored_from are
    the graph's warm-up (a held-out block's training frames before it): replayed, not scored."""

    seq: object
    graph_config: object
    pose6: np.ndarray
    var: np.ndarray
    scored_from: int = 0


class ReplaySource:
    """A measurement source for `run_sequence` that hands back cached network outputs."""

    def __init__(self, pose6: np.ndarray, var: np.ndarray):
        self.pose6, self.var = pose6, var

    def measure(self, k: int):
        if not np.isfinite(self.pose6[k - 1]).all():
            return None
        return self.pose6[k - 1], self.var[k - 1]


def cache_network_outputs(net, data: Path, names, progress: bool = False, imu_timing=None) -> list[CachedSequence]:
    """Run the network over each sequence as `run --mode network` does and keep its outputs (imu_timing: as `run
    --imu-timing`)."""
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    out = []
    for name in names:
        seq = _load_with_truth(net, Path(data), name, imu_timing)
        out.append(_network_outputs(net, seq, load_graph_config(default_graph_config(seq, Path(data))), progress))
    return out


def cache_held_out_blocks(net, blocks: HeldOutBlocks, progress: bool = False, imu_timing=None
                          ) -> list[CachedSequence]:
    """The network's outputs over each held-out block and the BLOCK_WARMUP_S before it, streamed as a sequence of
    its own (so its window starts empty at the warm-up's first frame), as `cache_network_outputs` does."""
    from hybrid_vio.pipeline import default_graph_config, load_graph_config
    out = []
    for name in blocks.seqs:
        seq = _load_with_truth(net, blocks.data, name, imu_timing)
        config = load_graph_config(default_graph_config(seq, blocks.data))
        warmup = int(round(BLOCK_WARMUP_S / np.median(np.diff(seq.cam_t_s))))
        for first, end in blocks.holdout.block_spans(len(seq) - 1):
            start = max(0, first - warmup)
            out.append(_network_outputs(net, seq.frames(start, end + 1), config, progress, first - start))
    return out


def _network_outputs(net, seq, graph_config, progress: bool, scored_from: int = 0) -> CachedSequence:
    """The network run over seq as `run --mode network` runs it, kept with seq (without images) for replays."""
    from hybrid_vio.pipeline import run_sequence
    result = run_sequence(seq, "network", model=net, progress=progress)
    return CachedSequence(dataclasses.replace(seq, images=None), graph_config, result.net_pose6, result.net_var,
                          scored_from)


def _load_with_truth(net, data: Path, name: str, imu_timing=None):
    from hybrid_vio.datasets import load_sequence
    seq = load_sequence(data, name, imu_timing, net.cfg.visual.image_channels)
    if seq.gt is None:
        raise HybridVioError(f"sequence {name} has no ground truth to fit on", path=data)
    return seq


# ---------------------------------------------------------------- scoring a candidate
def normalised_errors(cached: list[CachedSequence]) -> list[np.ndarray]:
    """Per sequence (M, 6): the network's errors divided by its predicted sigma, scored pairs with a prediction
    only."""
    from hybrid_vio.uncertainty import pose6_errors
    out = []
    for c in cached:
        z = (pose6_errors(c.pose6, c.seq.gt) / np.sqrt(c.var))[c.scored_from:]
        out.append(z[np.isfinite(z).all(axis=1)])
    return out


def evaluate_model(cached: list[CachedSequence], model: FusionNoiseModel, consistency: bool = False) -> dict:
    """Fused online devkit errors of the replayed sequences (pooled and per sequence), the score, the share of the
    network's errors inside the 95% ellipse of the variance the model implies, and (if asked) the graph's own
    1 s relative-motion consistency; each over the scored frames of each sequence (`CachedSequence.scored_from`)."""
    from scipy.stats import chi2

    from hybrid_vio.metrics import KittiSegmentErrors, frame_step_errors, kitti_relative_errors, step_error_pct
    from hybrid_vio.pipeline import run_sequence
    from hybrid_vio.uncertainty import RelativeMotionConsistency, pose6_errors
    lengths = segment_lengths(cached)
    parts, per_seq, nees, relative, steps, distances = [], {}, [], [], [], []
    for c in cached:
        check = RelativeMotionConsistency(c.seq, CONSISTENCY_LAG_FRAMES, c.scored_from) if consistency else None
        result = run_sequence(c.seq, "fused", graph_config=c.graph_config, source=ReplaySource(c.pose6, c.var),
                              fusion_noise=model, on_frame=check)
        scored = slice(c.scored_from, None)
        gt, fused = c.seq.gt.subset(scored), result.trajectory.subset(scored)
        errors = kitti_relative_errors(gt, fused, lengths)
        parts.append(errors)
        step, distance = frame_step_errors(gt, fused)
        steps.append(step)
        distances.append(distance)
        per_seq[c.seq.name] = {"t_rel_pct": errors.t_rel_pct, "r_rel_deg_per_100m": errors.r_rel_deg_per_100m,
                               "step_error_pct": step_error_pct(step, distance),
                               "segments": errors.segments, "gated": result.stats["gated"]}
        err, var = pose6_errors(c.pose6, c.seq.gt)[scored], c.var[scored]
        ok = np.isfinite(err).all(axis=1)
        nees.append(np.sum(err[ok] ** 2 / model.marginal_variance(var[ok]), axis=1))
        if check is not None:
            relative.append(check.nees)
    pooled = KittiSegmentErrors.concatenate(parts)
    step = step_error_pct(np.concatenate(steps), np.concatenate(distances))
    out = {"model": model.to_dict(), "name": model.name, "segment_lengths_m": list(lengths),
           "t_rel_pct": pooled.t_rel_pct,
           "r_rel_deg_per_100m": pooled.r_rel_deg_per_100m, "step_error_pct": step, "per_seq": per_seq,
           "network_errors_in_95_ellipse": float(np.mean(np.concatenate(nees) <= chi2.ppf(0.95, 6)))}
    out["score"] = sum(out[k] for k in SCORE_TERMS)
    if consistency:
        all_nees = np.concatenate(relative)
        out["graph_relative_in_95_ellipse"] = float(np.mean(all_nees <= chi2.ppf(0.95, 6)))
        out["graph_relative_nees_mean"] = float(np.mean(all_nees))
    return out


def jittered(cached: list[CachedSequence]) -> list[CachedSequence]:
    """The validation sequences with their camera stamps jittered by ROBUSTNESS_JITTER_S (network outputs kept)."""
    from hybrid_vio.faults import jitter_timestamps
    return [dataclasses.replace(c, seq=jitter_timestamps(c.seq, ROBUSTNESS_JITTER_S, ROBUSTNESS_SEED)) for c in cached]


def score_candidate(cached: list[CachedSequence], cached_jittered: list[CachedSequence],
                    model: FusionNoiseModel) -> dict:
    """`evaluate_model` on the validation sequences, with the fused t_rel under 10 ms stamp jitter and whether
    the candidate is robust (that t_rel within ROBUSTNESS_MAX_RATIO of the clean one). A candidate whose graph
    diverges gets no figures (None), is not robust, ranks last, and says why (`diverged`); one that diverges only
    with the stamps jittered keeps its clean figures and is not robust (`jitter_diverged`)."""
    from hybrid_vio.errors import GraphDiverged
    try:
        row = evaluate_model(cached, model)
    except GraphDiverged as err:
        log.warning("fusion model %s: %s", model.name, err)
        return {"model": model.to_dict(), "name": model.name, "t_rel_pct": None, "r_rel_deg_per_100m": None,
                "step_error_pct": None, "score": None, "network_errors_in_95_ellipse": None, "per_seq": {},
                "jitter_t_rel_pct": None, "robust": False, "diverged": str(err)}
    try:
        jitter = evaluate_model(cached_jittered, model)["t_rel_pct"]
    except GraphDiverged as err:  # clean figures kept; as fragile as a candidate can be
        log.warning("fusion model %s, with the stamps jittered: %s", model.name, err)
        row.update(jitter_t_rel_pct=None, robust=False, jitter_diverged=str(err))
        return row
    row.update(jitter_t_rel_pct=jitter, robust=bool(jitter <= ROBUSTNESS_MAX_RATIO * row["t_rel_pct"]))
    return row


def segment_lengths(cached: list[CachedSequence]) -> tuple[float, ...]:
    """The devkit's segment lengths (100 ... 800 m), or a tenth of them (10 ... 80 m) when the validation
    sequences hold no 100 m segment (short sequences, e.g. a drone's): the same for every candidate."""
    return segment_lengths_of([c.seq.gt for c in cached])


def segment_lengths_of(ground_truths) -> tuple[float, ...]:
    """`segment_lengths` of the validation sequences' ground-truth trajectories (checkable before any work)."""
    from hybrid_vio.metrics import DEVKIT_LENGTHS_M, kitti_relative_errors
    for lengths in (DEVKIT_LENGTHS_M, tuple(x / 10 for x in DEVKIT_LENGTHS_M)):
        if any(kitti_relative_errors(gt, gt, lengths).segments for gt in ground_truths):
            return tuple(lengths)
    raise HybridVioError("the validation sequences are too short for a relative error over 10 m")


# ---------------------------------------------------------------- candidates
def autocorrelation(z: list[np.ndarray], max_lag: int = max(ACF_FIT_LAGS)) -> np.ndarray:
    """(max_lag, 6) autocorrelation of the normalised errors at lags 1..max_lag, pooled over sequences.

    The errors are taken as zero-mean (the network is trained to be unbiased over its training data), not centred
    on each sequence's own mean: a sequence's constant bias is part of its correlated error, and centring would
    hide it (and bias the estimate of a slowly decaying autocorrelation downwards)."""
    num, den = np.zeros((max_lag, 6)), np.zeros(6)
    for x in z:
        den += np.sum(x * x, axis=0)
        for lag in range(1, max_lag + 1):
            if len(x) > lag:
                num[lag - 1] += np.sum(x[:-lag] * x[lag:], axis=0)
    return num / np.maximum(den, 1e-300)


def fit_offset_process(acf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Share a (6,) and correlation rho (6,) over one frame interval (the model's rho_dt_s) of an offset
    n_k = rho n_k-1 + u_k (in units of its sigma) under white noise, whose autocorrelation is a * rho^lag: a
    log-linear least-squares fit over the lags where the acf exceeds 0.05."""
    lags = np.arange(1, len(acf) + 1)
    share, rho = np.zeros(6), np.zeros(6)
    for i in range(6):
        keep = acf[:, i] > 0.05
        if keep.sum() < 2:
            continue
        slope, intercept = np.polyfit(lags[keep], np.log(acf[keep, i]), 1)
        share[i] = np.clip(np.exp(intercept), 0.0, 0.99)
        rho[i] = np.clip(np.exp(slope), 0.0, 0.995)
    return share, rho


@dataclass(frozen=True)
class Grid:
    """The per-group scales the candidates are built on: translation across the optical axis (t_x, t_y), along it
    (t_z; None: the same scale as across it), rotation."""

    trans_scales: tuple[float, ...] = TRANS_SCALES
    along_axis_scales: tuple[float, ...] | None = TRANS_SCALES
    rot_scales: tuple[float, ...] = ROT_SCALES
    correlated_trans_scales: tuple[float, ...] = CORRELATED_TRANS_SCALES
    correlated_rot_scales: tuple[float, ...] = CORRELATED_ROT_SCALES
    acf_fit_lags: tuple[int, ...] = ACF_FIT_LAGS


DECADES = (1.0, 10.0, 100.0, 1000.0)
GRIDS = {
    "full": Grid(),
    # the same span at a decade per step and no correlated models (fragile in every fit so far): 66 candidates
    # instead of 222, for the fit at the end of `hybrid-vio train` on CPU
    "decades": Grid(trans_scales=DECADES, along_axis_scales=DECADES, rot_scales=DECADES,
                    correlated_trans_scales=(), correlated_rot_scales=()),
    # the two baselines and the full grid's correlated models alone (26 candidates): to study those without
    # replaying the 196 inflated ones; what it picks is the best of them, not of every model
    "correlated": Grid(trans_scales=(), along_axis_scales=None, rot_scales=()),
}
"""The named candidate grids (`hybrid-vio fit-fusion --grid`, the train config's fusion_grid)."""


def grid_model(across: float, along: float, rot: float) -> FusionNoiseModel:
    """The inflated model with scale `across` on t_x, t_y, `along` on t_z and `rot` on the rotations; labelled
    'grid tA rR' when across == along, else 'grid txyA tzB rR'."""
    label = f"grid t{across:g} r{rot:g}" if across == along else f"grid txy{across:g} tz{along:g} r{rot:g}"
    return FusionNoiseModel("inflated", scale=(across, across, along, rot, rot, rot), label=label)


def candidate_models(cached: list[CachedSequence], grid: Grid = Grid()) -> list[FusionNoiseModel]:
    """Every noise model fitting compares (see the module docstring); scales in pose 6-vector order [t, psi]."""
    acf = autocorrelation(normalised_errors(cached), max(grid.acf_fit_lags))
    lag1 = np.clip(acf[0], 0.0, 0.99)
    models = [PER_FRAME.replace(label="per_frame"),
              FusionNoiseModel("inflated", scale=tuple((1 + lag1) / (1 - lag1)), label="autocorrelation")]
    for ts in grid.trans_scales:
        for tz in (ts,) if grid.along_axis_scales is None else grid.along_axis_scales:
            for rs in grid.rot_scales:
                models.append(grid_model(ts, tz, rs))
    frame_dt_s = frame_interval_s(cached)
    for max_lag in grid.acf_fit_lags:
        share, rho = fit_offset_process(acf[:max_lag])
        for ts in grid.correlated_trans_scales:
            for rs in grid.correlated_rot_scales:
                models.append(correlated_model(share, rho, frame_dt_s, ts, ts, rs, max_lag))
    return models


def correlated_model(share, rho, rho_dt_s: float, across: float, along: float, rot: float, lag: int
                     ) -> FusionNoiseModel:
    """The correlated model with offset share and rho (6,) (`fit_offset_process` over `lag` lags), rho per rho_dt_s,
    and the scales of `grid_model`; labelled 'correlated L<lag> tA rR' or '... txyA tzB rR' as grid_model labels."""
    scales = f"t{across:g}" if across == along else f"txy{across:g} tz{along:g}"
    return FusionNoiseModel("correlated", scale=(across, across, along, rot, rot, rot), correlated_share=tuple(share),
                            rho=tuple(rho), rho_dt_s=rho_dt_s, label=f"correlated L{lag} {scales} r{rot:g}")


def frame_interval_s(cached: list[CachedSequence]) -> float:
    """The median camera frame interval (s) of the sequences: the lag of the autocorrelation a correlated model's
    rho is fitted at (FusionNoiseModel's default where there are none)."""
    steps = [np.diff(c.seq.cam_t_s) for c in cached]
    steps = np.concatenate(steps) if steps else np.zeros(0)
    return float(np.median(steps)) if len(steps) else FusionNoiseModel.rho_dt_s


def fit(cached: list[CachedSequence], progress: bool = False, grid: Grid = Grid(), jobs: int = 1
        ) -> tuple[FusionNoiseModel, list[dict]]:
    """Score every candidate (in `jobs` processes); returns the best robust model and the table (one dict per
    candidate, robust ones first, each part by score), the baseline and the best with the graph's relative-motion
    consistency. The replays are deterministic, so the table does not depend on jobs."""
    table = ranked_scores(cached, candidate_models(cached, grid), progress, jobs)
    if "diverged" in table[0]:
        raise HybridVioError(f"the graph diverged with every one of the {len(table)} fusion model candidates on the "
                             f"validation sequences (first: {table[0]['diverged']})")
    if not table[0]["robust"]:
        log.warning("every fusion model candidate is fragile under 10 ms timestamp jitter: taking the best score")
        table.sort(key=lambda row: ("diverged" in row, "jitter_diverged" in row, _rank_score(row)))
    best = FusionNoiseModel.from_dict(table[0]["model"])
    for row in (table[0], next(r for r in table if r["name"] == "per_frame")):
        if "diverged" not in row:
            row.update(evaluate_model(cached, FusionNoiseModel.from_dict(row["model"]), consistency=True))
    return best, table


def ranked_scores(cached: list[CachedSequence], models: list[FusionNoiseModel], progress: bool = False,
                  jobs: int = 1) -> list[dict]:
    """Each model's row (`score_candidate`), robust ones first, each part by score (a diverged one last)."""
    table = _evaluate_all(cached, models, progress, jobs)
    table.sort(key=lambda row: (not row["robust"], _rank_score(row)))
    return table


def _rank_score(row: dict) -> float:
    """A table row's score for ranking: a candidate whose graph diverged has none and ranks last."""
    return np.inf if row["score"] is None else row["score"]


def _evaluate_all(cached, models, progress: bool, jobs: int) -> list[dict]:
    from tqdm import tqdm

    from hybrid_vio.progress import progress_bar
    bar = progress_bar(len(models), "fusion models", unit="model", enabled=progress) or tqdm(disable=True)
    cached_jittered = jittered(cached)
    if jobs <= 1:
        rows = []
        for model in models:
            rows.append(score_candidate(cached, cached_jittered, model))
            bar.update()
        bar.close()
        return rows
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from hybrid_vio.threads import one_thread_environment

    # spawn, not fork: a forked child would inherit torch's thread pools in whatever state they are; one thread
    # per worker, the jobs are the parallelism
    with one_thread_environment(), ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                                       initializer=_worker_init,
                                                       initargs=(cached, cached_jittered)) as pool:
        rows = []
        for row in pool.map(_worker_evaluate, models):
            rows.append(row)
            bar.update()
    bar.close()
    return rows


_WORKER_CACHED: dict = {}


def _worker_init(cached, cached_jittered) -> None:
    from hybrid_vio.threads import limit_worker_threads
    limit_worker_threads()
    _WORKER_CACHED.update(clean=cached, jittered=cached_jittered)


def _worker_evaluate(model: FusionNoiseModel) -> dict:
    return score_candidate(_WORKER_CACHED["clean"], _WORKER_CACHED["jittered"], model)


def format_table(table: list[dict]) -> str:
    lines = [f"{'model':<28}{'t_rel %':>9}{'r_rel':>9}{'step %':>9}{'score':>9}{'jitter t_rel':>14}{'net in 95%':>12}"
             f"{'graph 1 s in 95%':>18}"]
    for row in table:
        if "diverged" in row:
            lines.append(f"{row['name']:<28}diverged: {row['diverged']}")
            continue
        graph = row.get("graph_relative_in_95_ellipse")
        jitter = row.get("jitter_t_rel_pct")
        jitter_text = "diverged !" if "jitter_diverged" in row else \
            "-" if jitter is None else f"{jitter:.3f}" + ("" if row.get("robust", True) else " !")
        step = row.get("step_error_pct")  # tables stored before the score had it
        lines.append(f"{row['name']:<28}{row['t_rel_pct']:>9.3f}{row['r_rel_deg_per_100m']:>9.3f}"
                     + (f"{step:>9.3f}" if step is not None else f"{'-':>9}")
                     + f"{row['score']:>9.3f}{jitter_text:>14}{100 * row['network_errors_in_95_ellipse']:>11.1f}%"
                     + (f"{100 * graph:>17.1f}%" if graph is not None else f"{'-':>18}"))
    lines.append("fused online, validation segments pooled; step % = RMS frame-to-frame translation error over the "
                 "mean distance per frame; score = t_rel % + r_rel deg/100 m + step % (lower is better); "
                 "jitter t_rel = t_rel with the camera stamps jittered by 10 ms, ! = fragile (over 2x the clean "
                 "t_rel: not chosen); net in 95% = share of the network's errors inside the 95% ellipse of the "
                 "variance the model implies; graph 1 s = share of 10-frame relative motions inside the graph's 95% ellipse")
    return "\n".join(lines)


# ---------------------------------------------------------------- the checkpoint entry
def fit_checkpoint(checkpoint: Path, val_data: Path, seqs=None, out: Path | None = None,
                   progress: bool = False, grid: Grid = Grid(), jobs: int = 1, blocks: bool = False,
                   train_data: Path | None = None, train_config: Path | None = None, imu_timing=None
                   ) -> tuple[FusionNoiseModel, list[dict]]:
    """Fit the fusion noise model of `checkpoint` on its validation sequences in `val_data` and write the checkpoint
    with it to `out` (default: in place). seqs: default the checkpoint's recorded validation sequences. blocks: fit on
    the held-out blocks of its calibration hold-out too, read from train_data (default: the recorded folder);
    train_config: the hold-out of a checkpoint that records none (`holdout_from_train_config`). imu_timing: a KITTI
    IMU timing file, as `run --imu-timing` takes it (the train config's `imu_timing`)."""
    from hybrid_vio.checkpoint import load_checkpoint, load_network, save_checkpoint
    checkpoint, val_data = Path(checkpoint), Path(val_data)
    ckpt = load_checkpoint(checkpoint)
    record = ckpt.get("validation")
    if seqs is None:
        if not record:
            raise HybridVioError("the checkpoint records no validation sequences: name them with --seqs",
                                 path=checkpoint)
        seqs = list(record["sequences"])
    check_validation(record, val_data, seqs)
    if not record:
        log.warning(f"{checkpoint} records no validation sequences: recording {' '.join(seqs)} of {val_data} as its "
                    "validation set (fit-fusion will refuse any other sequence from now on)")
        record = validation_record(val_data, seqs)
    holdout = ckpt.get("calibration_holdout")
    if blocks and not holdout and train_config is not None:
        holdout = holdout_from_train_config(ckpt, Path(train_config), Path(train_data or val_data))
        log.warning(f"{checkpoint} records no calibration hold-out: recording that of {train_config} "
                    f"({' '.join(holdout['sequences'])} of {holdout['data']})")
    held = held_out_blocks(holdout, train_data) if blocks else None
    net = load_network(checkpoint, expect_fusion_noise=False)
    cached = cache_network_outputs(net, val_data, seqs, progress, imu_timing)
    if held is not None:
        cached += cache_held_out_blocks(net, held, progress, imu_timing)
    best, table = fit(cached, progress, grid, jobs)
    fitted_on = {"sequences": list(seqs), "data": str(val_data)}
    if held is not None:
        fitted_on["held_out_blocks"] = {"data": str(held.data), "sequences": list(held.seqs),
                                        "warmup_s": BLOCK_WARMUP_S, "blocks": [c.seq.name for c in cached[len(seqs):]]}
    ckpt.update(fusion_noise=best.to_dict(), validation=record,
                fusion_fit={**fitted_on, "score": " + ".join(SCORE_TERMS),
                            "robustness": f"jitter_t_rel_pct <= {ROBUSTNESS_MAX_RATIO:g} x t_rel_pct",
                            "table": table})
    if holdout:
        ckpt["calibration_holdout"] = holdout
    save_checkpoint(Path(out) if out is not None else checkpoint,
                    {k: v for k, v in ckpt.items() if k not in ("format", "version")})
    return best, table
