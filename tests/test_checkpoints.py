"""The shipped checkpoints: they load, README quotes the figures kept next to each (NAME.json, written by
`benchmarks/checkpoint_figures.py --write`), and (slow) a fresh run on each test set reproduces them."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from hybrid_vio import resources
from hybrid_vio.online import MODES

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from checkpoint_figures import (IMU_SOURCE, TEST_SETS, differences, imu_sources,  # noqa: E402
                                kitti_motion_data, measure)

NAMES = sorted(TEST_SETS)


def _figures(name: str) -> dict:
    return json.loads(resources.checkpoint_figures_path(resources.checkpoint_path(name)).read_text())


def test_every_shipped_checkpoint_has_its_figures():
    assert sorted(n.removesuffix(".pt") for n in resources.shipped_checkpoints()) == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_shipped_checkpoint_loads_with_a_fitted_variance_scale(name):
    from hybrid_vio.checkpoint import load_network
    net = load_network(resources.checkpoint_path(name))
    assert net.cfg.visual.image_height == 64 and net.cfg.visual.image_width == 192  # CPU scale
    assert np.all(np.isfinite(net.variance_scale)) and np.all(net.variance_scale > 0)
    assert not np.allclose(net.variance_scale, 1.0)  # fitted on the validation sequences
    expected = _figures(name)
    assert expected["checkpoint"] == f"{name}.pt" and expected["command"].startswith("hybrid-vio ")
    assert sorted(expected["figures"]) == TEST_SETS[name]["sequences"]


@pytest.mark.parametrize("name", NAMES)
def test_readme_quotes_the_figures_of_each_checkpoint(name):
    """Each sequence's README row holds the file's t_rel of every mode, the network's r_rel (2 decimals), the fused
    r_rel (3 decimals: with the gyro it is a few hundredths of a degree per 100 m) and the share of the network's
    errors in its 95% ellipse."""
    rows = [line for line in (REPO / "README.md").read_text().splitlines() if line.startswith("| ")]
    for seq, fig in _figures(name)["figures"].items():
        wanted = [f"{fig[m]['t_rel_pct']:.2f}" for m in MODES]
        wanted += [f"{fig['network']['r_rel_deg_per_100m']:.2f}", f"{fig['fused']['r_rel_deg_per_100m']:.3f}"]
        wanted.append(f"{100 * fig['share_in_95_ellipse']:.1f}%")
        matching = [r for r in rows if r.startswith(f"| {seq} |")
                    and all(w in [c.strip() for c in r.split("|")] for w in wanted)]
        assert matching, (name, seq, wanted)


@pytest.mark.parametrize("name", NAMES)
def test_the_figures_name_the_imu_of_each_test_sequence_that_a_fresh_render_gives(name):
    """Both test sets are rendered with the simulated IMU (the demo's synthetic one; --kitti's for 09 and 10,
    whatever the KITTI folder holds); the slow tests check a fresh render against the file."""
    assert _figures(name)["imu_source"] == {seq: IMU_SOURCE for seq in TEST_SETS[name]["sequences"]}


def _calib_files(root: Path, sources: dict) -> None:
    """A KITTI-layout folder whose sequences' calib.yaml and imu/NN.mat say `sources` ({seq: 'real' | ...})."""
    from hybrid_vio.datasets.kitti import KittiImuTiming, kitti_calibration, write_sequence_calib
    (root / "imu").mkdir(parents=True, exist_ok=True)
    for seq, source in sources.items():
        write_sequence_calib(root, seq, kitti_calibration(seq), KittiImuTiming(), source)
        (root / "imu" / f"{seq}.mat").write_bytes(b"")


def test_test_sequences_with_their_real_imu_are_neither_compared_nor_written(tmp_path, capsys):
    """On the acceptance machines 09 and 10 come with their real IMU: a mismatch against the simulated-IMU figures
    would read as a regression, so the script says why it does not compare, in one line."""
    from checkpoint_figures import main
    _calib_files(tmp_path, {"09": "real", "10": "simulated"})
    before = resources.checkpoint_figures_path(resources.checkpoint_path("ema_vio_kitti_motion")).read_bytes()
    for extra in ([], ["--write"]):
        assert main(["ema_vio_kitti_motion", "--data", str(tmp_path)] + extra) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "09 (real IMU)" in err and "(09 simulated)" in err and "10 (" not in err
    assert resources.checkpoint_figures_path(resources.checkpoint_path("ema_vio_kitti_motion")).read_bytes() == before


def test_a_data_folder_without_the_test_sequences_is_one_line(tmp_path, capsys):
    from checkpoint_figures import main
    assert main(["ema_vio_kitti_motion", "--data", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "test sequence 09 is not in" in err


def test_rendering_the_test_set_ignores_a_real_imu_in_the_kitti_folder(tmp_path, monkeypatch):
    import hybrid_vio.synthetic.generate as generate
    kitti = tmp_path / "kitti"
    (kitti / "imu").mkdir(parents=True)
    for seq in ("09", "10"):
        (kitti / "imu" / f"{seq}.mat").write_bytes(b"real IMU of the acceptance machines")
    calls = []

    def fake_generate(kitti_root, seqs, out, *, imu_dir=None, **kwargs):
        calls.append(imu_dir)
        assert imu_dir is not None and not any(Path(imu_dir).iterdir())
        (Path(out) / "poses").mkdir(parents=True, exist_ok=True)
        for seq in seqs:
            (Path(out) / "poses" / f"{seq}.txt").write_text("")
        _calib_files(Path(out), {seq: "simulated" for seq in seqs})

    monkeypatch.setattr(generate, "generate_kitti_motion", fake_generate)
    root = tmp_path / "render"
    kitti_motion_data(kitti, root)
    kitti_motion_data(kitti, root)  # rendered, simulated: reused
    assert len(calls) == 1
    _calib_files(root, {"09": "real"})  # an earlier render with the real IMU is not reused
    kitti_motion_data(kitti, root)
    assert len(calls) == 2


@pytest.mark.slow
def test_synthetic_checkpoint_reproduces_its_figures(tmp_path):
    from checkpoint_figures import demo_data
    expected = _figures("ema_vio_synthetic")
    data = demo_data(tmp_path / "demo_data")
    assert imu_sources(data, TEST_SETS["ema_vio_synthetic"]["sequences"]) == expected["imu_source"]
    got = measure("ema_vio_synthetic", data)
    assert differences(expected["figures"], got, expected["tolerance"]) == []


@pytest.mark.slow
def test_kitti_motion_checkpoint_reproduces_its_figures(tmp_path, kitti_dir):
    """Renders KITTI motion 09 and 10 from the shared ground truth (simulated IMU, as the shipped figures)."""
    expected = _figures("ema_vio_kitti_motion")
    data = kitti_motion_data(kitti_dir, tmp_path / "kitti_motion")
    assert imu_sources(data, TEST_SETS["ema_vio_kitti_motion"]["sequences"]) == expected["imu_source"]
    got = measure("ema_vio_kitti_motion", data)
    assert differences(expected["figures"], got, expected["tolerance"]) == []
