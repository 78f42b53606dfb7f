"""Statistics and determinism of the network emulator (jaxcomp.data.network)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxcomp.data.network import (
    NetworkConfig,
    commands_known_at,
    emulate,
    expected_loss_fraction,
    latest_available,
    latest_odometry,
    odometry_arrivals,
    replay_schedule,
)
from jaxcomp.domains import domain_of
from jaxcomp.errors import ConfigError

RATE = 30.0


def _stream(seconds: float, rate: float = RATE, t0: float = 1.7e9) -> np.ndarray:
    # Absolute epoch stamps: the emulator must not assume relative times.
    return t0 + np.arange(int(seconds * rate)) / rate


@pytest.mark.parametrize("skip, hz", [(0, 30.0), (5, 5.0), (10, 30.0 / 11.0)])
def test_skip_keeps_one_of_every_k_plus_one(skip, hz):
    t = _stream(66.0)
    arr = emulate(t, NetworkConfig(skip=skip))
    np.testing.assert_array_equal(arr.index, np.arange(0, t.size, skip + 1))
    assert arr.n_sent == len(arr) == math.ceil(t.size / (skip + 1))
    rate = (len(arr) - 1) / (arr.send_time[-1] - arr.send_time[0])
    assert rate == pytest.approx(hz, rel=1e-6)  # float64 epoch stamps carry ~1e-7 s error


def test_fixed_delay_is_exact_without_jitter():
    t = _stream(10.0)
    arr = emulate(t, NetworkConfig(delay_ms=250.0))
    np.testing.assert_allclose(arr.latency, 0.25, atol=1e-6)
    assert len(arr) == t.size


@pytest.mark.parametrize("kind", ["gaussian", "uniform"])
def test_jitter_mean_and_std(kind):
    t = _stream(600.0)  # 18000 frames
    cfg = NetworkConfig(delay_ms=500.0, jitter_ms=40.0, jitter=kind, keep_order=False, seed=3)
    lat_ms = emulate(t, cfg).latency * 1e3
    # Standard error of the mean is 40 / sqrt(18000) ~= 0.3 ms.
    assert lat_ms.mean() == pytest.approx(500.0, abs=1.5)
    assert lat_ms.std() == pytest.approx(40.0, rel=0.03)
    if kind == "uniform":
        half = math.sqrt(3.0) * 40.0
        assert lat_ms.min() >= 500.0 - half - 1e-6 and lat_ms.max() <= 500.0 + half + 1e-6


def test_latency_never_negative_and_order_kept():
    t = _stream(60.0)
    arr = emulate(t, NetworkConfig(delay_ms=5.0, jitter_ms=50.0, seed=1))
    assert np.all(arr.latency >= 0)
    assert np.all(np.diff(arr.receive_time) >= 0)
    assert np.all(np.diff(arr.index) > 0)  # keep_order: arrival order == send order


def test_out_of_order_arrivals_never_show_an_older_frame():
    t = _stream(60.0)
    arr = emulate(t, NetworkConfig(delay_ms=100.0, jitter_ms=60.0, keep_order=False, seed=2))
    assert np.any(np.diff(arr.index) < 0), "jitter this large must reorder some frames"
    shown = latest_available(arr, np.arange(t[0], t[-1] + 1.0, 1 / 30.0))
    valid = shown[shown >= 0]
    assert np.all(np.diff(valid) >= 0)


def test_burst_loss_fraction_matches_theory():
    t = _stream(3600.0)  # one hour at 30 Hz
    cfg = NetworkConfig(burst_rate_hz=0.1, burst_mean_s=2.0, seed=7)
    arr = emulate(t, cfg)
    lost = 1.0 - len(arr) / arr.n_sent
    expected = expected_loss_fraction(cfg)
    assert expected == pytest.approx(1 - math.exp(-0.2))
    # ~360 bursts: the loss fraction's relative spread is ~ 1/sqrt(360) ~= 5 %.
    assert lost == pytest.approx(expected, rel=0.2)
    # Losses come in bursts: the lost frames form runs of ~ 2 s * 30 Hz = 60 frames.
    kept = np.zeros(t.size, bool)
    kept[arr.index] = True
    starts = np.flatnonzero(np.diff(kept.astype(int)) == -1)
    mean_run = (~kept).sum() / max(starts.size, 1)
    assert 30 < mean_run < 120


def test_bursts_apply_after_skip():
    t = _stream(600.0)
    cfg = NetworkConfig(skip=5, burst_rate_hz=0.2, burst_mean_s=1.0, seed=11)
    arr = emulate(t, cfg)
    assert arr.n_sent == math.ceil(t.size / 6)
    assert np.all(arr.index % 6 == 0)
    assert len(arr) < arr.n_sent


def test_deterministic_from_seed():
    t = _stream(120.0)
    cfg = NetworkConfig(delay_ms=250, jitter_ms=30, burst_rate_hz=0.2, burst_mean_s=1.0, seed=5)
    a, b = emulate(t, cfg), emulate(t, cfg)
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.receive_time, b.receive_time)
    c = emulate(t, NetworkConfig(**{**cfg.__dict__, "seed": 6}))
    assert not np.array_equal(a.receive_time[:100], c.receive_time[:100])


def test_latest_available_and_replay_schedule():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    arr = emulate(t, NetworkConfig(delay_ms=250.0))
    disp = np.array([0.0, 0.2499, 0.25, 0.36, 0.56])
    np.testing.assert_array_equal(latest_available(arr, disp), [-1, -1, 0, 1, 3])
    frame, horizon = replay_schedule(arr, t, disp)
    np.testing.assert_array_equal(frame, [-1, -1, 0, 1, 3])
    assert np.isnan(horizon[0]) and np.isnan(horizon[1])
    np.testing.assert_allclose(horizon[2:], [0.25, 0.26, 0.26])


def test_commands_are_not_delayed():
    # Frames and commands share the robot clock. With a 500 ms delay the frame captured at t=1.0
    # is first shown at 1.5, but the commands issued up to the display time are all known.
    t = np.arange(0.0, 3.0, 1 / 30.0)
    cmd_t = np.arange(0.0, 3.0, 1 / 20.0)
    arr = emulate(t, NetworkConfig(delay_ms=500.0))
    frame, horizon = replay_schedule(arr, t, np.array([1.5]))
    assert t[frame[0]] == pytest.approx(1.0)
    known = commands_known_at(cmd_t, 1.5)
    assert cmd_t[known[-1]] == pytest.approx(1.5)
    assert known.size == 31
    assert horizon[0] == pytest.approx(0.5)


def test_config_validation():
    with pytest.raises(ValueError, match="skip"):
        NetworkConfig(skip=-1)
    with pytest.raises(ValueError, match="delay_ms"):
        NetworkConfig(delay_ms=float("nan"))
    with pytest.raises(ValueError, match="jitter"):
        NetworkConfig(jitter="laplace")
    # The domains live on the fields (jaxcomp.domains): one message per field, no numpy reprs.
    with pytest.raises(ConfigError, match=r"NetworkConfig.skip must be an integer >= 0, got 2.5"):
        NetworkConfig(skip=2.5)
    with pytest.raises(ConfigError, match=r"burst_mean_s must be a finite number >= 0, got -0.1$"):
        NetworkConfig(burst_mean_s=np.float64(-0.1))
    with pytest.raises(ConfigError, match="seed must be an integer >= 0"):
        NetworkConfig(seed=-1)
    assert domain_of(NetworkConfig, "delay_ms").describe() == "a finite number >= 0"
    assert NetworkConfig(skip=np.int64(5)).skip == 5
    with pytest.raises(ValueError, match="increasing"):
        emulate(np.array([0.0, 0.2, 0.1]), NetworkConfig())


def test_odometry_is_one_message_per_frame_never_skipped():
    t = _stream(10.0)
    cfg = NetworkConfig(delay_ms=250.0, skip=5, burst_rate_hz=0.5, burst_mean_s=1.0,
                        odom_delay_ms=40.0, seed=4)
    recv = odometry_arrivals(t, cfg)
    # Every frame's odometry arrives, skipped or lost images included, 40 ms after capture.
    assert recv.shape == t.shape
    np.testing.assert_allclose(recv - t, 0.04, atol=1e-6)
    assert len(emulate(t, cfg)) < t.size / 6 + 1
    # None: the images' delay.
    same = odometry_arrivals(t, NetworkConfig(delay_ms=250.0, skip=5))
    np.testing.assert_allclose(same - t, 0.25, atol=1e-6)
    assert NetworkConfig(delay_ms=250.0).odometry_delay_ms == 250.0
    assert NetworkConfig(delay_ms=250.0, odom_delay_ms=0.0).odometry_delay_ms == 0.0


@pytest.mark.parametrize("kind", ["gaussian", "uniform"])
def test_odometry_jitter_and_its_own_random_stream(kind):
    t = _stream(600.0)
    base = dict(delay_ms=300.0, jitter_ms=20.0, jitter=kind, keep_order=False, seed=9)
    lat_ms = (odometry_arrivals(t, NetworkConfig(**base, odom_delay_ms=80.0)) - t) * 1e3
    assert lat_ms.mean() == pytest.approx(80.0, abs=1.0)
    assert lat_ms.std() == pytest.approx(20.0, rel=0.03)
    # Adding the channel changes no image's arrival.
    a = emulate(t, NetworkConfig(**base))
    b = emulate(t, NetworkConfig(**base, odom_delay_ms=80.0))
    np.testing.assert_array_equal(a.receive_time, b.receive_time)
    # Its jitter is not the images' jitter.
    img_lat = a.latency * 1e3 - 300.0
    assert abs(np.corrcoef(img_lat, lat_ms - 80.0)[0, 1]) < 0.05


def test_latest_odometry():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    recv = odometry_arrivals(t, NetworkConfig(delay_ms=500.0, odom_delay_ms=50.0))
    np.testing.assert_array_equal(latest_odometry(recv, [0.0, 0.05, 0.149, 0.1501, 0.9]),
                                  [-1, 0, 0, 1, 3])
    # Out of order: the newest captured frame that has arrived, never an older one later.
    t = _stream(30.0)
    recv = odometry_arrivals(t, NetworkConfig(odom_delay_ms=30.0, jitter_ms=40.0,
                                              keep_order=False, seed=3))
    assert np.any(np.diff(recv) < 0)
    d = np.arange(t[0], t[-1] + 1.0, 1 / 30.0)
    got = latest_odometry(recv, d)
    assert np.all(np.diff(got[got >= 0]) >= 0)
    for tau, j in zip(d[::37], got[::37], strict=True):
        arrived = np.flatnonzero(recv <= tau)
        assert j == (arrived.max() if arrived.size else -1)
    assert latest_odometry(np.zeros(0), [1.0]).tolist() == [-1]


def test_odometry_delay_domain():
    with pytest.raises(ConfigError, match=r"odom_delay_ms must be a finite number >= 0"):
        NetworkConfig(odom_delay_ms=-1.0)
    assert domain_of(NetworkConfig, "odom_delay_ms").optional
