"""The comfort law's slow traversal of the driveline's play (issue 10), on the law and on the HIL plant."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from truck_drivetrain.controllers import ComfortControlLaw, ControllerError


def ramp(law, requests, dt=0.01):
    return np.array([law.update(k * dt, m, 0.0, 0.0) for k, m in enumerate(requests)])


def test_the_band_is_crossed_at_the_play_rate_and_the_rest_at_the_rate_limit():
    law = ComfortControlLaw(k_d=0.0, rate_limit=1000.0, torque_min=-300.0, torque_max=900.0,
                            play_band=20.0, play_rate=100.0, play_torque=5.0)
    out = ramp(law, [-150.0] + [825.0] * 200)
    d = np.diff(out) / 0.01
    inside = (out[:-1] >= -15.0) & (out[1:] <= 25.0)           # periods spent wholly in the band
    assert inside.sum() >= 38 and np.allclose(d[inside], 100.0)               # there: play_rate
    assert np.allclose(d[(out[:-1] >= 25.0) & (out[1:] < 825.0)], 1000.0)   # beyond it: the rate limit
    # the band's 40 N·m take 0.4 s, the other 935 N·m of the tip-in 0.935 s at 1000 N·m/s
    t_done = np.argmax(out >= 825.0) * 0.01
    assert t_done == pytest.approx(0.935 + 0.4, abs=0.011)
    # and the tip-out back through it, downwards
    law.reset()
    down = ramp(law, [825.0] + [-150.0] * 300)
    dd = np.diff(down) / 0.01
    inside = (down[:-1] <= 25.0) & (down[1:] >= -15.0)
    assert inside.sum() >= 38 and np.allclose(dd[inside], -100.0)


def test_without_a_band_the_law_is_what_it_was():
    a = ComfortControlLaw(k_d=50.0)
    b = ComfortControlLaw(k_d=50.0, play_band=0.0, play_rate=7.0, play_torque=123.0)
    rng = np.random.default_rng(0)
    req = np.where(np.arange(300) < 100, 150.0, 825.0)
    w1, w11 = rng.normal(100, 1, 300), rng.normal(100 / 121.5, 0.01, 300)
    t = np.arange(300) * 0.01
    assert np.array_equal(a.run(t, req, w1, w11), b.run(t, req, w1, w11))


def test_bad_play_settings_are_refused_with_the_value():
    with pytest.raises(ControllerError, match='play_rate = 0.0 N·m/s; expected a rate > 0'):
        ComfortControlLaw(play_band=10.0, play_rate=0.0)
    with pytest.raises(ControllerError, match='play_band = -1'):
        ComfortControlLaw(play_band=-1.0)


def test_on_the_hil_plant_the_band_softens_the_clunk_the_rate_limit_leaves():
    # the study of examples/hil_plant_study.py: play 0.01 rad, lag 0.1 s, delay 0.02 s, a 60-tooth
    # wheel sensor; a tip-in, a tip-out to engine braking (crossing the play) and back
    path = Path(__file__).resolve().parent.parent / 'examples' / 'hil_plant_study.py'
    spec = importlib.util.spec_from_file_location('hil_plant_study', path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)

    def law(band):
        return ComfortControlLaw(121.5, k_d=0.0, rate_limit=1000.0, torque_min=-300.0, torque_max=900.0,
                                 play_band=band, play_rate=150.0, play_torque=10.0)

    def peak_jerk_at_clunks(r):
        alpha = study.PLANT['backlash'] / 2
        closed = np.abs(r['theta']) > alpha
        clunks = np.flatnonzero(closed[1:] & ~closed[:-1]) + 1
        assert clunks.size, 'the run must cross the play'
        jerk = np.abs(np.diff(r['a'])) * study.RATE
        return max(jerk[c:c + 50].max() for c in clunks)

    rate_only, banded = study.run(law(0.0)), study.run(law(40.0))
    assert peak_jerk_at_clunks(banded) < 0.9 * peak_jerk_at_clunks(rate_only)
    gain = lambda r: r['v'][-1] - r['v'][0]  # noqa: E731
    assert gain(banded) >= 0.95 * gain(rate_only)
