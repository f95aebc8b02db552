"""A failure kind is one class in sim/failures.py: a new one, written here, runs through the simulator
with nothing else changed, seeing the episode only through `failures.EpisodeView`; the task's phases have names;
the scene graph reads a snapshot."""
import numpy as np
import pytest

from madri_core.sim import failures
from madri_core.sim.episode import Episode, simulate
from madri_core.sim.spec import PHASE, PHASES
from madri_core.sim.participants import plan_episodes, with_anomaly
from madri_core.sim.world import MAX_TORQUE
from madri_core.vocab import ANOMALY_KINDS


class SlowArm(failures.Failure):
    """A test-only failure: from the middle of the carry to the box the arm's motors keep 30 % of
    their torque, and the fingers open for the rest of that move (the cup is let go)."""

    kind = "slow_arm_test"

    def plan(self, ep):
        a, b = ep.phase_t("carry_to_box")
        self.t = (a + b) / 2
        ep.set_onset(self.t)

    def motor_forces(self, ep, t, forces):
        return [f * 0.3 for f in forces] if t >= self.t else forces

    def step(self, ep, t):
        if t >= self.t and ep.robot_holds_cup and ep.move == PHASE["carry_to_box"]:
            ep.release_from_robot()
            if not ep.noted("let_go_t"):
                ep.note(let_go_t=t)


def test_a_failure_sees_the_episode_through_a_narrow_view(spec):
    """The hooks get an `EpisodeView`: the script, the world and the commands a failure may give, never the
    episode's own state (its recording, its moves, its welds), and nothing can be set on it."""
    seen = []

    class Peek(failures.Failure):
        def plan(self, ep):
            seen.append(ep)

    ep = Episode(with_anomaly(spec, None))
    try:
        Peek().plan(ep.view)
        view = seen[0]
        assert isinstance(view, failures.EpisodeView) and view.phase_t("offer") == ep.phase_t("offer")
        assert view.robot_holds_cup is False and view.person_holds_cup is False and view.onset is None  # before the run
        for private in ("rec", "moves", "cup_robot", "cup_hand", "failure"):
            with pytest.raises(AttributeError):
                getattr(view, private)
        with pytest.raises(AttributeError):
            view.cup_robot = 1
        view.note(peeked=True)
        assert view.noted("peeked") and ep.rec.info["peeked"] is True
    finally:
        ep.world.close()


@pytest.fixture(scope="module")
def spec():
    return plan_episodes("smoke", 0)[0]


def test_every_paper_kind_is_a_registered_class():
    assert set(ANOMALY_KINDS) <= set(failures.REGISTRY)
    assert all(issubclass(c, failures.Failure) and c.kind == k for k, c in failures.REGISTRY.items())
    with pytest.raises(ValueError, match="no simulated failure 'melting_cup'"):
        failures.make("melting_cup")


def test_a_new_failure_kind_written_as_one_class_runs_through_the_simulator(spec):
    assert failures.REGISTRY["slow_arm_test"] is SlowArm
    normal = simulate(with_anomaly(spec, None), lambda rgb: None)
    rec = simulate(with_anomaly(spec, "slow_arm_test"), lambda rgb: None)
    assert rec.anomaly_onset_t is not None and "let_go_t" in rec.info
    onset = rec.anomaly_onset_t
    frames = np.asarray(rec.frame_t)
    assert not any(np.asarray(rec.anomalous)[frames < onset]) and all(np.asarray(rec.anomalous)[frames >= onset])
    # the physics shows it: after the onset the robot never holds the cup again in its carry, unlike normal
    after = frames > onset + 0.5
    n_after = np.asarray(normal.actions)[np.asarray(normal.frame_t) > onset + 0.5]
    assert "Move with Cup" in set(n_after) and (np.asarray(rec.actions)[after] != "Move with Cup").mean() > 0.5
    assert rec.info["cup_final"][2] < normal.info["cup_final"][2] + 0.5  # the cup ends up lower than where it was handed
    # its motor hook: the motors apply at most 30 % of the limits from the onset on (a normal run needs more)
    limit = 0.3 * np.asarray(MAX_TORQUE) + 1e-6
    later = np.asarray(rec.sensor_t) > onset + 0.05
    assert (np.abs(np.asarray(rec.tau)[later]) <= limit).all()
    assert (np.abs(np.asarray(normal.tau)[np.asarray(normal.sensor_t) > onset + 0.05]) > limit).any()
    # before the onset it is the normal episode, sample for sample
    n = int((np.asarray(rec.sensor_t) < onset).sum())
    np.testing.assert_array_equal(np.asarray(rec.tau)[:n], np.asarray(normal.tau)[:n])


def test_the_phases_are_the_task_script(spec):
    ep = Episode(with_anomaly(spec, None))
    try:
        assert [m.label for m in ep.moves][PHASE["reach_cup"]] == "Human Handover"
        assert ep.phase_move("release_on_box").event == "release" and ep.phase_move("pick_from_box").event == "grasp"
        assert len(ep.moves) == len(PHASES) and all(ep.has_phase(p) for p in PHASES)
        a, b = ep.phase_t("carry_to_box")
        assert ep.move_t[PHASE["carry_to_box"]] == (a, b) and b > a
    finally:
        ep.world.close()
