"""Operator enrolment: a person whose normal scores sit higher and wider than the calibration's gets back the
calibration's false-alarm rate once enrolled, and their failures still stand out; the file is JSON that is
refused with another bundle, with broken maps, or with too few clips for the main detector."""
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from madri_core.live import enrol as E
from madri_core.live.calibrate import Calibration


@dataclass
class _Det:
    calibration: Calibration


@dataclass
class _Bundle:
    path: Path
    detectors: dict
    model: str = "all"


def _bundle(tmp_path, name="b", seed=0) -> _Bundle:
    rng = np.random.default_rng(seed)
    d = tmp_path / name
    d.mkdir()
    (d / "bundle.json").write_text(json.dumps({"format": "madri-bundle/1", "seed": seed}))
    return _Bundle(d, {"all": _Det(Calibration(rng.lognormal(0.0, 0.5, 1500))),
                       "vision": _Det(Calibration(rng.lognormal(-1.0, 0.3, 1500)))})


def test_an_enrolled_operator_gets_the_calibrations_false_alarm_rate_back_and_failures_still_stand_out(tmp_path):
    """A person whose normal scores sit higher and wider (log-normal 0.6, 0.8 against the calibration's 0, 0.5):
    unenrolled, 25x the rate at alpha 0.01; enrolled on 80 clips, the rate averaged over 20 enrolments lies
    within a factor 2 of alpha (one enrolment's IQR from 80 clips is itself uncertain: 0.7-4.6x alpha in a
    first look), every enrolment far closer than none, and failures (x e^2.5) are still flagged."""
    b = _bundle(tmp_path)
    cal = b.detectors["all"].calibration
    rates = {0.01: [], 0.05: []}
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        person = lambda n: rng.lognormal(0.6, 0.8, n)  # noqa: E731
        e = E.fit(b, {"all": person(80), "vision": rng.lognormal(-1.0, 0.3, 80)}, "P9")
        normal = person(20_000)
        for a in rates:
            raw = (cal.pvalues(normal) <= a).mean()
            mapped = (cal.pvalues(e.map("all", normal)) <= a).mean()
            assert raw > 5 * a, (a, raw)
            assert mapped < raw / 3, (seed, a, raw, mapped)
            rates[a].append(mapped)
        assert (cal.pvalues(e.map("all", person(2_000) * np.exp(2.5))) <= 0.05).mean() > 0.8
    for a, r in rates.items():
        assert 0.5 * a <= np.mean(r) <= 2 * a, (a, np.mean(r))
    # a detector without a map leaves its scores as they are
    np.testing.assert_array_equal(E.Enrolment("x", "", {}).map("all", [1.0, 2.0]), [1.0, 2.0])


def test_the_file_round_trips_and_is_refused_with_another_bundle_or_broken_maps(tmp_path):
    b, other = _bundle(tmp_path, "b", 0), _bundle(tmp_path, "other", 1)
    rng = np.random.default_rng(2)
    e = E.fit(b, {"all": rng.lognormal(0, 1, 40), "vision": rng.lognormal(0, 1, 5)}, "P9", ["p9_t01"], 8)
    assert "vision" in e.unmapped and "5 enrolment clips" in e.unmapped["vision"]
    f = e.save(tmp_path / "P9.json")
    back = E.load(f, b)
    assert back.maps == e.maps and back.recordings == ["p9_t01"] and back.stride == 8 and back.scores == e.scores
    assert len(e.scores) == 40
    np.testing.assert_allclose(back.map("all", [0.3, 3.0]), e.map("all", [0.3, 3.0]))
    with pytest.raises(E.EnrolmentError, match="measured with another bundle"):
        E.load(f, other)
    d = json.loads(f.read_text())
    d["maps"]["all"]["iqr"] = 0.0
    f.write_text(json.dumps(d))
    with pytest.raises(E.EnrolmentError, match="positive spreads"):
        E.load(f)
    f.write_text("{not json")
    with pytest.raises(E.EnrolmentError, match="not valid JSON"):
        E.load(f)
    f.write_text(json.dumps({"format": "madri-bundle/1"}))
    with pytest.raises(E.EnrolmentError, match="expected 'madri-enrolment/1'"):
        E.load(f)


def test_too_few_clips_for_the_main_detector_stops_with_what_to_do(tmp_path):
    b = _bundle(tmp_path)
    with pytest.raises(E.EnrolmentError, match="12 enrolment clips.*needs 20.*record more normal handovers"):
        E.fit(b, {"all": np.ones(12)}, "P9")
    with pytest.raises(E.EnrolmentError, match="no spread in its enrolment scores"):
        E.fit(b, {"all": np.ones(40)}, "P9")


def test_an_operator_narrower_than_the_calibration_is_never_scored_higher_for_being_enrolled(tmp_path):
    """Enrolment takes back false alarms; it never raises a score. An operator whose enrolment clips sit lower
    and narrower than the calibration's (log-normal -0.5, 0.15 against 0, 0.5; a fused model's evidence, mostly
    near zero, looks like this on a few recordings) would otherwise have every score above their median
    stretched 3x further out: a normal clip of theirs in their own tail would alarm."""
    b = _bundle(tmp_path)
    cal = b.detectors["all"].calibration
    rng = np.random.default_rng(7)
    e = E.fit(b, {"all": rng.lognormal(-0.5, 0.15, 80), "vision": rng.lognormal(-1.0, 0.3, 80)}, "P9")
    assert e.maps["all"]["iqr"] < e.maps["all"]["cal_iqr"] / 2  # the narrow operator, as planted
    normal = rng.lognormal(-0.5, 0.3, 20_000)  # their normal work is a little wider than the few enrolment clips
    mapped = e.map("all", normal)
    assert (mapped <= normal).all()
    for a in (0.01, 0.05):
        assert (cal.pvalues(mapped) <= a).mean() <= (cal.pvalues(normal) <= a).mean() + 1e-12
    # and a person above the calibration still comes down to it (the first test), failures still flagged
    high = rng.lognormal(0.6, 0.8, 20_000)
    e_high = E.fit(b, {"all": rng.lognormal(0.6, 0.8, 80), "vision": rng.lognormal(-1.0, 0.3, 80)}, "P10")
    assert (cal.pvalues(e_high.map("all", high)) <= 0.05).mean() < (cal.pvalues(high) <= 0.05).mean() / 3
