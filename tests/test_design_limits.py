"""A design.json synth cannot write, or could write only as an experiment its
own reader refuses, is refused when it is read: exit 2, one line naming the
file, the trial and the setting, no warning before it, nothing written.
The limits are the experiment reader's (`io.first_outside`,
`io.validate_load`) and the protocols' (durations >= 0 s, 3 to
`io.MAX_TRIAL_SAMPLES` samples); the writer refuses what slips past them."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffmuscle import cli, design, io, protocols
from diffmuscle.experiment import Experiment, load_from_spec

LOAD = {"C_deg_per_Nm": 200.0, "zeta": 1.0, "f_n_hz": 2.0, "phi_nom_deg": 86.7}


def _trial(kind, settings, name="t"):
    return {"kind": kind, "name": name, "settings": settings, "repetitions": 1}


# (id, design.json trial, what the message names after "design.json: ", then the reason)
CASES = [
    # a zero-length sinusoid was an IndexError in protocols._imposed_torque
    (
        "sinusoid of 0 s",
        _trial("passive_sinusoid", {"duration_s": 0.0}, "ps"),
        "trials[0] (ps).settings.duration_s: 0 sample(s) at T_sp = 0.1 s; a trial needs at least 3",
    ),
    (
        "sinusoid of -3 s",
        _trial("passive_sinusoid", {"duration_s": -3}, "ps"),
        "trials[0] (ps).settings.duration_s: must be a duration >= 0 s, got -3",
    ),
    (
        "negative rest",
        _trial("isometric_train", {"pulse_width_us": 100.0, "rest_before_s": -5.0}),
        "trials[0] (t).settings.rest_before_s: must be a duration >= 0 s, got -5.0",
    ),
    # 1e12 s was a MemoryError (72.8 TiB)
    (
        "train of 1e12 s",
        _trial("isometric_train", {"pulse_width_us": 100.0, "duration_s": 1e12}),
        "trials[0] (t).settings.duration_s: 1e+12 s is 1e+13 samples at T_sp = 0.1 s, more than the 500000 a trial may have",
    ),
    (
        "rests of 3e4 s each",
        _trial("isometric_train", {"pulse_width_us": 100.0, "rest_before_s": 3e4, "rest_after_s": 3e4}),
        "trials[0] (t).settings.rest_before_s + duration_s + rest_after_s: 600050 samples in all, more than the 500000",
    ),
    (
        "ramp at 1e-9 deg/s",
        _trial("isokinetic_ramp", {"velocity_deg_per_s": 1e-9, "max_ramp_s": 1e12}, "r"),
        "trials[0] (r).settings.velocity_deg_per_s, excursion_deg, max_ramp_s: a ramp of 3e+11 samples, more than the 500000",
    ),
    (
        "ramp at 1e6 deg/s",
        _trial("isokinetic_ramp", {"velocity_deg_per_s": 1e6}, "r"),
        "trials[0] (r).settings.low_angle_deg, excursion_deg, velocity_deg_per_s: the ramp's far end at 100090 is beyond +-10000",
    ),
    # pulse widths, angles and loads the experiment reader refuses were written
    (
        "pulse width -100 us",
        _trial("isometric_train", {"pulse_width_us": -100.0, "angle_deg": 90.0, "duration_s": 1.0}),
        "trials[0] (t).settings.pulse_width_us: -100 is outside [0, 100000] us",
    ),
    (
        "pulse width 1e6 us",
        _trial("isometric_train", {"pulse_width_us": 1e6}),
        "trials[0] (t).settings.pulse_width_us: 1e+06 is outside [0, 100000] us",
    ),
    (
        "angle 2e4 deg",
        _trial("isometric_train", {"pulse_width_us": 100.0, "angle_deg": 2e4}),
        "trials[0] (t).settings.angle_deg: 20000 is beyond +-10000 deg",
    ),
    (
        "compliance 1e-300",
        _trial("loaded_burst", {"load_spec": {**LOAD, "C_deg_per_Nm": 1e-300}}, "lb"),
        "trials[0] (lb).settings.load_spec.C_deg_per_Nm: must be >= 0.001, got 1e-300",
    ),
    (
        "f_n 1e300 Hz",
        _trial("loaded_burst", {"load_spec": {**LOAD, "f_n_hz": 1e300}}, "lb"),
        "trials[0] (lb).settings.load_spec.f_n_hz: must be <= 1000.0, got 1e+300",
    ),
    (
        "sequence to 1e6 deg",
        _trial("imposed_sequence", {"angle_deg": [0, 1e6, 0], "pulse_width_us": [0, 0, 0]}, "s"),
        "trials[0] (s).settings.angle_deg[1]: 1e+06 is beyond +-10000 deg",
    ),
    # 1e308 printed numpy's RuntimeWarnings before the error
    (
        "sinusoid of 1e308",
        _trial("passive_sinusoid", {"frequency_hz": 1e308, "amplitude_deg": 1e308}, "ps"),
        "trials[0] (ps).settings.center_deg, amplitude_deg: an angle of -1e+308 is beyond +-10000 deg",
    ),
    (
        "sinusoid at 1e308 Hz",
        _trial("passive_sinusoid", {"frequency_hz": 1e308}, "ps"),
        "trials[0] (ps).settings.frequency_hz: must lie in [0, 5] Hz (up to 1/(2*T_sp)), got 1e+308",
    ),
    (
        "no pulse width",
        _trial("isometric_train", {"angle_deg": 90.0}),
        "trials[0] (t).settings: missing setting(s) ['pulse_width_us'] for isometric_train",
    ),
]


@pytest.mark.parametrize(("trial", "message"), [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_synth_refuses_the_design_when_it_reads_it(tmp_path, capsys, trial, message):
    folder, out = tmp_path / "d", tmp_path / "out"
    folder.mkdir()
    # a second, good trial first: the bad one is refused before any trial is simulated
    good = _trial("isometric_train", {"pulse_width_us": 100.0, "duration_s": 1.0}, "good")
    (folder / "design.json").write_text(json.dumps({"trials": [good, trial]}))
    argv = ["--no-cache", "synth", "--truth", "cat_soleus_default", "--design", str(folder), "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    expected = f"diffmuscle synth: error: {folder / 'design.json'}: {message.replace('trials[0]', 'trials[1]')}"
    lines = err.strip().splitlines()
    assert lines[-1].startswith(expected), err
    assert "Traceback" not in err and "warning" not in err
    assert not out.exists()


def test_the_check_is_the_reader_s_and_a_passing_design_reads_back(tmp_path):
    truth = io.shipped_params()
    ok = [
        _trial(
            "isometric_train",
            {"pulse_width_us": 1e5, "angle_deg": -1e4, "duration_s": 0.3, "rest_before_s": 0, "rest_after_s": 0},
        ),
        _trial("passive_sinusoid", {"center_deg": 9990.0, "amplitude_deg": 10.0, "frequency_hz": 5.0, "duration_s": 0.3}, "ps"),
    ]
    pairs = design.specs_from_dict({"trials": ok}, truth=truth)
    exp = design.design_experiment({"trials": ok}, truth)
    assert [t.n_samples for t in exp.trials] == [3, 3] and [r for _, r in pairs] == [1, 1]
    io.write_experiment(tmp_path / "e", exp)
    back = io.read_experiment(tmp_path / "e")
    assert back.trials[0].pulse_width_us.tolist() == [1e5] * 3 and back.trials[0].angle_deg.tolist() == [-1e4] * 3
    assert np.max(back.trials[1].angle_deg) <= 1e4
    # just past the reader's limits: refused by the design check, and by the reader alike
    for key, value, column in (("pulse_width_us", 100000.5, "pulse_width_us"), ("angle_deg", -10000.5, "angle_deg")):
        bad = [_trial("isometric_train", {**ok[0]["settings"], key: value})]
        with pytest.raises(ValueError, match=rf"design\.json: trials\[0\] \(t\)\.settings\.{key}: "):
            design.specs_from_dict({"trials": bad}, truth=truth)
        assert io.first_outside(column, [value]) == 0


def test_a_written_trial_fits_the_reader_s_file_size():
    # a written row holds four floats' repr (at most 24 characters each), 3 commas and a newline
    assert len(repr(-1.7976931348623157e308)) == 24
    assert 100 * io.MAX_TRIAL_SAMPLES + len("t_s,pulse_width_us,angle_deg,torque_Nm\n") <= io.MAX_CSV_BYTES


def test_the_writer_refuses_what_the_reader_would(tmp_path):
    truth = io.shipped_params()
    train = protocols.isometric_train(truth, 100.0, duration_s=1.0)
    high_pw = train.replace(pulse_width_us=np.where(train.pulse_width_us > 0, 2e5, 0.0))
    stiff = train.replace(load=load_from_spec({**LOAD, "C_deg_per_Nm": 1e-4}), protocol="load")
    cases = [
        (high_pw, r"trial '\w+', sample 10: pulse_width_us 200000 is outside \[0, 100000\] us"),
        (stiff, r"trial '\w+': load\.C_deg_per_Nm: must be >= 0\.001, got 0\.0001"),
    ]
    n = io.MAX_TRIAL_SAMPLES + 1
    long = train.replace(t_s=np.arange(n) * 0.1, angle_deg=np.full(n, 90.0), torque_Nm=np.zeros(n), pulse_width_us=np.zeros(n))
    cases.append((long, rf"trial '\w+': {n} samples, more than the 500000 a trial may have; nothing written"))
    for trial, message in cases:
        with pytest.raises(io.InputError, match=message):
            io.write_experiment(tmp_path / "e", Experiment(0.1, (trial,)))
        assert not (tmp_path / "e").exists()


_durations = st.floats(-1e3, 1e7, allow_nan=False) | st.sampled_from([0.0, 0.04, 0.05, 0.1, 1e300])


@settings(max_examples=200, deadline=None)
@given(
    rest_before=_durations,
    duration=_durations,
    rest_after=_durations,
    pulse_width=st.floats(-1e6, 1e6, allow_nan=False) | st.sampled_from([0.0, 1e5, 1e5 + 1e-9]),
    angle=st.floats(-2e4, 2e4, allow_nan=False),
)
def test_a_train_either_is_refused_by_name_or_builds_a_readable_trial(rest_before, duration, rest_after, pulse_width, angle):
    truth = _TRUTH
    s = {"pulse_width_us": pulse_width, "angle_deg": angle, "rest_before_s": rest_before, "duration_s": duration}
    s["rest_after_s"] = rest_after
    try:
        design.specs_from_dict({"trials": [_trial("isometric_train", s)]}, truth=truth)
    except ValueError as e:
        assert str(e).startswith("design.json: trials[0] (t).settings."), e
        return
    angles, pws = protocols.protocol_inputs("isometric_train", truth, "t", s)
    # what passes is a trial the reader reads: 3 to MAX_TRIAL_SAMPLES samples, every value in its limits
    assert 3 <= pws.size <= io.MAX_TRIAL_SAMPLES and angles.shape == pws.shape
    assert io.first_outside("pulse_width_us", pws) is None and io.first_outside("angle_deg", angles) is None
    assert min(rest_before, duration, rest_after) >= 0 and round(duration / 0.1) >= 1
    assert pws.size == sum(round(x / 0.1) for x in (rest_before, duration, rest_after))
    assert math.isfinite(float(np.sum(pws)))


_TRUTH = io.shipped_params()
