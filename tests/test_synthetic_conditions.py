"""Hard conditions and sensor faults: their statistics and their effect on the written files."""
import numpy as np
import pytest

from hybrid_vio.synthetic import conditions as cnd
from hybrid_vio.synthetic.config import ConditionsConfig


def test_image_noise_follows_the_read_plus_shot_model():
    rng = np.random.default_rng(0)
    for light in ("day", "overcast", "low_light"):
        cond = ConditionsConfig(light=light, image_noise_std=2.0)
        e = cnd.EXPOSURE[light]
        radiance = np.full((400, 400), 0.5, np.float32)
        img = cnd.form_image(radiance, cond, rng).astype(float)
        dn = 255 * e.gain * 0.5
        assert img.mean() == pytest.approx(dn, abs=0.3)
        sigma = np.sqrt((2.0 * e.read_noise_factor) ** 2 + e.shot_noise * dn)
        assert img.std() == pytest.approx(np.sqrt(sigma**2 + 1 / 12), rel=0.03)  # + rounding
    # low light is darker and has a far lower signal-to-noise ratio than day
    day, dark = (cnd.form_image(radiance, ConditionsConfig(light=l), np.random.default_rng(1)).astype(float)
                 for l in ("day", "low_light"))
    assert dark.mean() < 0.5 * day.mean() and day.mean() / day.std() > 5 * dark.mean() / dark.std()


def test_flicker_gains_have_the_configured_log_std_and_are_seeded():
    g = cnd.flicker_gains(20000, 0.2, np.random.default_rng(3))
    assert np.log(g).std() == pytest.approx(0.2, rel=0.05)
    assert np.array_equal(g, cnd.flicker_gains(20000, 0.2, np.random.default_rng(3)))
    assert np.all(cnd.flicker_gains(10, 0.0, np.random.default_rng(3)) == 1.0)


def test_dropped_frames_keep_frame_zero_and_match_the_probability():
    d = cnd.dropped_frames(50000, 0.1, np.random.default_rng(0))
    assert not d[0] and d.mean() == pytest.approx(0.1, abs=0.005)


def test_imu_gaps_cover_the_drawn_intervals_and_the_fill_is_linear_inside_them():
    rng = np.random.default_rng(5)
    n, period = 3001, 0.1
    valid = cnd.imu_gaps(n, period, 3.0, (0.5, 2.0), rng)
    assert valid.shape == (n - 1,) and valid.dtype == np.uint8
    bad = np.flatnonzero(valid == 0)
    runs = np.split(bad, np.flatnonzero(np.diff(bad) > 1) + 1)
    assert 5 <= len(runs) <= 40  # 5 minutes at 3 per minute (runs may merge)
    assert all(5 <= len(r) <= 60 for r in runs[:-1])  # 0.5-2 s (merged runs may be longer)
    rows = np.random.default_rng(1).normal(size=((n - 1) * 10 + 1, 6))
    filled = cnd.fill_imu_gaps(rows, valid, 10)
    ok_rows = np.ones(len(rows), bool)
    for r in runs:
        r0, r1 = r[0] * 10, (r[-1] + 1) * 10
        line = rows[r0] + (rows[r1] - rows[r0]) * np.linspace(0, 1, r1 - r0 + 1)[:, None]
        assert np.allclose(filled[r0:r1 + 1], line)
        ok_rows[r0 + 1:r1] = False
    assert np.array_equal(filled[ok_rows], rows[ok_rows])


def test_jitter_keeps_times_increasing_with_the_configured_std():
    t = np.arange(20000) * 0.1
    j = cnd.jitter_times(t, 0.003, np.random.default_rng(2))
    assert np.all(np.diff(j) > 0)
    assert (j - t).std() == pytest.approx(0.003, rel=0.03)


def test_describe_names_every_switch():
    text = cnd.describe(ConditionsConfig(light="overcast", wet_ground=True, low_texture=True,
                                         motion_blur_exposure_s=0.02, exposure_flicker=0.1,
                                         dropped_frame_probability=0.05, imu_gaps_per_minute=1.0,
                                         timestamp_jitter_s=0.001))
    for word in ("overcast", "wet", "low texture", "blur", "flicker", "dropped", "IMU gaps", "jitter"):
        assert word in text
    assert cnd.describe(ConditionsConfig()) == "clear day"


@pytest.mark.parametrize("bad", [dict(wet_reflectivity=1.5), dict(motion_blur_samples=1),
                                 dict(dropped_frame_probability=0.9), dict(imu_gap_duration_s=(2.0, 1.0)),
                                 dict(timestamp_jitter_s=0.5)])
def test_out_of_range_conditions_are_refused(bad):
    with pytest.raises(ValueError):
        ConditionsConfig(**bad)
