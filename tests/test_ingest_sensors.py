"""Robot sensor windows: binning by stamps at mismatched rates, the stated rules for bad samples, every
bag format, and bad bags named in clear errors."""
import numpy as np
import pytest

from madri_core.ingest.sensors import SensorError, read_streams, sensor_block

from .bags import write_bag

ARM = "/franka_state_controller/joint_states"
GRIP = "/franka_gripper/joint_states"
FRANKA = "/franka_state_controller/franka_states"
DEFAULT = ["/franka_state_controller/franka_states:tau_J|/franka_state_controller/joint_states:effort",
           "/franka_gripper/joint_states:position"]
T0 = 1_767_225_600.0


def ramp(rate: float, dur: float, width: int, slope: float = 1.0):
    t = T0 + np.arange(int(dur * rate)) / rate
    return t, np.outer(t - T0, np.full(width, slope)) + np.arange(width)


def test_topics_at_1khz_and_30hz_bin_by_their_own_stamps(tmp_path):
    ta, va = ramp(1000, 3.0, 7)  # arm at 1 kHz: value = seconds since T0 (+ joint offset)
    tg, vg = ramp(30, 3.0, 2, slope=-1.0)  # gripper at 30 Hz: decreasing
    bag = write_bag(tmp_path / "b", {ARM: ("joint_state", ta, va, "effort"), GRIP: ("joint_state", tg, vg, "position")})
    streams = read_streams(bag, DEFAULT)
    assert [s.topic for s in streams] == [ARM, GRIP]  # no FrankaState here: the JointState effort alternative
    # window edges between samples of both rates (no tie to float rounding)
    block, ok = sensor_block(streams, T0 + 0.5004, T0 + 2.5004, bins=8)
    assert ok and block.shape == (72,)
    b = block.reshape(8, 9)
    edges = np.linspace(0.5004, 2.5004, 9)
    # max of an increasing ramp in [e0, e1): the last 1 kHz sample before e1
    np.testing.assert_allclose(b[:, 0], np.floor(edges[1:] * 1000) / 1000, atol=1e-5)
    np.testing.assert_allclose(b[:, 6] - b[:, 0], 6.0, atol=1e-5)
    # max of a decreasing ramp: the first 30 Hz sample at or after e0
    first = np.ceil(edges[:-1] * 30) / 30
    np.testing.assert_allclose(b[:, 7], -first, atol=1e-5)


def test_stated_rules_for_order_duplicates_nan_and_gaps(tmp_path):
    t = T0 + np.arange(0, 4.0, 1 / 30)
    v = np.ones((len(t), 7))
    v[:, 0] = np.arange(len(t))
    # out of order: swap two samples; duplicate stamps: the later one (value 500) wins
    t2, v2 = t.copy(), v.copy()
    t2[[10, 11]] = t2[[11, 10]]
    v2[[10, 11]] = v2[[11, 10]]
    t2 = np.append(t2, t[20])
    v2 = np.vstack([v2, np.r_[500.0, np.ones(6)]])
    # NaN in joint 2 for a whole bin; a 1 s dropout of everything from 2.5 s
    nan_bin = (t2 >= T0 + 1.0) & (t2 < T0 + 1.25)
    v2[nan_bin, 1] = np.nan
    keep = ~((t2 >= T0 + 2.5) & (t2 < T0 + 3.5))
    grip = np.ones((len(t), 2)) * 0.03
    bag = write_bag(tmp_path / "b", {ARM: ("joint_state", t2[keep], v2[keep], "effort"),
                                      GRIP: ("joint_state", t, grip, "position")})
    s = read_streams(bag, DEFAULT)[0]
    assert (np.diff(s.stamps) > 0).all()  # sorted, de-duplicated
    assert s.values[np.searchsorted(s.stamps, t[20]), 0] == 500.0  # the last duplicate kept
    blk, ok = sensor_block([s], T0 + 0.0, T0 + 2.0, bins=8)  # bins of 0.25 s
    b = blk.reshape(8, 7)
    assert b[2, 0] == 500.0  # the duplicate's value is the max of its bin, never its stamp
    assert ok and b[4, 1] == 1.0  # NaN bin carries the last valid value (0.03 s old at the bin's start)
    blk, ok = sensor_block([s], T0 + 2.0, T0 + 4.0, bins=8, max_gap_s=0.5)
    b = blk.reshape(8, 7)
    assert not ok  # the dropout is longer than max_gap_s
    assert np.isfinite(b[2]).all() and np.isnan(b[4:6]).all()  # 2.5-2.75 carried (< 0.5 s old), later bins missing
    assert np.isfinite(b[6:]).all()  # data again from 3.5 s


@pytest.mark.parametrize("fmt,storage", [("ros1", ""), ("ros2", "sqlite3"), ("ros2", "mcap")])
def test_franka_state_tau_j_is_preferred_in_every_bag_format(tmp_path, fmt, storage):
    t = T0 + np.arange(60) / 30
    tau = np.tile(np.arange(7) + 10.0, (60, 1))
    eff = np.zeros((60, 7))
    path = tmp_path / ("b.bag" if fmt == "ros1" else "b")
    bag = write_bag(path, {FRANKA: ("franka_state", t, tau, "tau_J"), ARM: ("joint_state", t, eff, "effort"),
                           GRIP: ("joint_state", t, np.full((60, 2), 0.02), "position")}, fmt, storage)
    streams = read_streams(bag, DEFAULT)
    assert streams[0].topic == FRANKA and streams[0].field == "tau_J"
    blk, ok = sensor_block(streams, T0, T0 + 1.0)
    assert ok
    np.testing.assert_allclose(blk.reshape(8, 9)[:, :7], np.tile(np.arange(7) + 10.0, (8, 1)))


def test_bad_bags_name_the_file(tmp_path):
    t = T0 + np.arange(30) / 30
    only_arm = write_bag(tmp_path / "arm_only", {ARM: ("joint_state", t, np.ones((30, 7)), "effort")})
    with pytest.raises(SensorError, match=r"arm_only.*gripper"):
        read_streams(only_arm, DEFAULT)
    with pytest.raises(SensorError, match="no field 'torque'"):
        read_streams(only_arm, [f"{ARM}:torque"])
    empty = write_bag(tmp_path / "empty", {})
    with pytest.raises(SensorError, match="empty.*no messages"):
        read_streams(empty, DEFAULT)
    with pytest.raises(SensorError, match="missing.*does not exist"):
        read_streams(tmp_path / "missing", DEFAULT)
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"\x00garbage" * 50)
    with pytest.raises(SensorError, match="junk.bag.*not a readable ROS bag"):
        read_streams(junk, DEFAULT)
    with pytest.raises(SensorError, match="topic:field"):
        read_streams(only_arm, ["no_colon_here"])


def test_dynamics_sees_an_impact_and_a_step_at_any_sample_rate():
    """The fast-motion block in seconds, not samples: a smooth motion sampled at 30 Hz and at 1 kHz gives about
    the same small values; an impulse raises the residual, a lost load the step; too few samples are NaN."""
    from madri_core.ingest.sensors import Stream, dynamics_block

    def stream(hz, impact=False, step=False):
        t = np.arange(0.0, 2.0, 1.0 / hz)
        x = 2.0 * np.sin(2 * np.pi * 0.3 * t)  # a slow arm motion
        if impact:
            x = x + 3.0 * np.exp(-((t - 1.0) / 0.02) ** 2)
        if step:
            x = x - 3.0 * (t > 1.0)
        return Stream("/arm", "tau", t, x[:, None])

    slow30, slow1k = (dynamics_block([stream(hz)], 0.0, 2.0)[0] for hz in (30, 1000))
    assert np.abs(slow30 - slow1k).max() < 0.05 and slow30.max() < 0.5
    hit, ok = dynamics_block([stream(1000, impact=True)], 0.0, 2.0)
    lost = dynamics_block([stream(1000, step=True)], 0.0, 2.0)[0]
    assert ok and hit[0] > 3 * slow1k[0] and lost[1] > 2.5 > 5 * slow1k[1]
    v, ok = dynamics_block([stream(30)], 0.0, 0.05)  # two samples in the window
    assert not ok and np.isnan(v).all()
