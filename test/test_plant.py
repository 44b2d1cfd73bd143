"""The HIL plant (shared/MODEL.md "The HIL plant"): backlash, engine lag, delay and map.

The backlash is checked against an independent construction written here:
scipy's solve_ivp (DOP853) on the dead-zone equations of motion, restarted
at every contact event, with the resistance evaluated continuously.
"""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from truck_drivetrain.integrators import Integrator
from truck_drivetrain.model import DrivetrainModel, ModelError
from truck_drivetrain.params import ParameterError, Params
from truck_drivetrain.plant import Plant

STEP = 0.001


def reference(m: DrivetrainModel, z0, segments, rate=100.0):
    """a (m/s²) at the record instants of piecewise-constant M_e segments [(t0, t1, M_e)], by solve_ivp."""
    n, p = m.n, m.params
    el, a = m.dead_zone
    M = np.diag(m.M)
    K0 = m.K - el.stiffness * np.outer(a, a)
    C0 = m.C - el.damping * np.outer(a, a)
    alpha = el.alpha

    def rhs(t, x, Me):
        q, qd = x[:n], x[n:]
        th, thd = a @ q, a @ qd
        closed = abs(th) > alpha
        T = el.stiffness * (th - alpha * np.sign(th)) + el.damping * thd if closed else 0.0
        f = -K0 @ q - C0 @ qd - a * T
        f[0] += Me
        f[m.wheel] += float(m.resistance_element.torque(p.r_d * qd[m.wheel]))
        return np.r_[qd, f / M]

    # the contact events are located (and counted); the error control handles the kink at each
    events = [lambda t, x, Me: a @ x[:n] - alpha, lambda t, x, Me: a @ x[:n] + alpha]
    x = np.array(z0[:2 * n], float)
    acc, contacts = [], 0
    for ta, tb, Me in segments:
        s = solve_ivp(rhs, (ta, tb), x, args=(Me,), method='DOP853', rtol=1e-11, atol=1e-13,
                      events=events, dense_output=True)
        acc += [p.r_d * rhs(tt, s.sol(tt), Me)[n + m.wheel]
                for tt in np.arange(round(ta * rate), round(tb * rate)) / rate]
        contacts += sum(len(te) for te in s.t_events)
        x = s.y[:, -1]
    return np.array(acc), contacts


def commands(segments, step=STEP):
    return np.concatenate([np.full(round((tb - ta) / step), Me) for ta, tb, Me in segments])


@pytest.mark.parametrize('v0', [1.0, 0.0])
def test_backlash_against_solve_ivp_through_tip_out_and_tip_in(v0):
    # drive side closed at 150 N·m, a tip-out to engine braking crosses to the coast side, a tip-in back
    m = DrivetrainModel(Params(backlash=0.01), 'series')
    plant = Plant(m, STEP)
    segs = [(0.0, 1.0, 150.0), (1.0, 3.0, -200.0), (3.0, 5.0, 825.0)]
    z0 = plant.equilibrium(150.0, v0)
    ref, contacts = reference(m, z0, segs)
    plant.reset(z0, 150.0)
    b = plant.run(commands(segs), 10)
    err = b.acceleration - ref
    peak = np.max(np.abs(ref))
    rms = np.sqrt(np.mean(err ** 2)) / peak
    print(f'v0 = {v0}: RMS error {rms:.2e} of the peak {peak:.3f} m/s², {plant.contact_changes} contact '
          f'changes (reference {contacts})')
    assert contacts >= 2 and plant.contact_changes >= 2
    theta = plant.twist(b.states)
    assert theta.max() > plant.alpha and theta.min() < -plant.alpha   # the play crossed both ways
    assert rms < 1e-3
    if v0 == 0.0:
        return  # at rest the rolling resistance's tanh(v/v_eps), held per step, dominates the error
    # without locating the contact inside the step (levels=0) the same run is visibly worse
    coarse = Plant(m, STEP, levels=0)
    coarse.reset(z0, 150.0)
    rms0 = np.sqrt(np.mean((coarse.run(commands(segs), 10).acceleration - ref) ** 2)) / peak
    print(f'  not located: {rms0:.2e}')
    assert rms < rms0 / 10


def test_start_closed_on_the_side_the_torque_pushes():
    for v0 in (0.0, 1.0):
        for M0, side in ((150.0, -1), (-200.0, 1)):
            m = DrivetrainModel(Params(backlash=0.02), 'series')
            plant = Plant(m, STEP)
            z0 = plant.equilibrium(M0, v0)
            theta = plant.twist(z0)
            assert np.sign(theta) == side and abs(theta) > plant.alpha
            # held under M0 it runs as the linear model from its equilibrium (no clunk at the start)
            plant.reset(z0, M0)
            b = plant.run(np.full(500, M0), 10)
            assert plant.contact_changes == 0
            lin = DrivetrainModel(Params(), 'series')
            x0 = lin.equilibrium(M0, v0)
            states, tq = next(Integrator(lin, 'exact', STEP).run(x0, np.full(500, M0), 10, block_records=50))
            np.testing.assert_allclose(b.acceleration, lin.acceleration(states, tq), rtol=0, atol=1e-9)


def test_no_torque_passes_inside_the_play():
    m = DrivetrainModel(Params(backlash=0.05), 'series')
    plant = Plant(m, STEP)
    z0 = plant.equilibrium(150.0, 1.0)
    plant.reset(z0, 150.0)
    b = plant.run(commands([(0, 0.5, 150.0), (0.5, 2.0, -200.0)]), 1)
    inside = plant.play_open(b.states)
    assert inside.sum() > 10
    assert np.all(m.shaft_torques(b.states)['half_shafts'][inside] == 0.0)
    # the wheel then feels only the resistance: a = r_d·Q11/J11
    w = m.wheel
    free = m.params.r_d * m.resistance(b.states[inside]) / m.M[w, w]
    np.testing.assert_allclose(b.acceleration[inside], free, rtol=1e-9, atol=1e-12)


def test_energy_is_kept_across_many_contacts_without_damping_or_resistance():
    p = Params(backlash=0.01, zeta_mesh=0.0, f=0.0, KA=0.0)
    m = DrivetrainModel(p, 'series')
    plant = Plant(m, STEP)
    z0 = plant.equilibrium(800.0, 0.0)   # wound up by 800 N·m, then the engine lets go
    plant.reset(z0, 0.0)
    b = plant.run(np.zeros(20000), 10)
    E = m.energy(b.states)
    change = (E[-1] - E[0]) / E[0]
    drift = np.max(np.abs(E - E[0])) / E[0]
    print(f'{plant.contact_changes} contact changes over 20 s: energy change {change:.2e}, '
          f'largest drift {drift:.2e} of {E[0]:.1f} J')
    assert plant.contact_changes > 20
    assert drift < 1e-6


def test_without_backlash_the_plant_is_the_exact_integrator_bit_for_bit():
    m = DrivetrainModel(Params(), 'series')
    plant = Plant(m, STEP)
    x0 = m.equilibrium(150.0, 1.0)
    plant.reset(plant.equilibrium(150.0, 1.0), 150.0)
    cmd = commands([(0, 1.0, 150.0), (1.0, 2.0, 825.0)])
    b = plant.run(cmd, 10)
    states, _ = next(Integrator(m, 'exact', STEP).run(x0, cmd, 10, block_records=200))
    assert np.array_equal(b.states, states)


@pytest.mark.parametrize('lag,delay', [(0.1, 0.0), (0.1, 0.02), (0.05, 0.005), (0.0, 0.02)])
def test_engine_torque_step_response_is_the_analytic_one(lag, delay):
    m = DrivetrainModel(Params(engine_lag=lag, engine_delay=delay), 'series')
    plant = Plant(m, STEP)
    M1, M2, t0 = 150.0, 825.0, 0.5
    plant.reset(plant.equilibrium(M1, 1.0), M1)
    b = plant.run(commands([(0, t0, M1), (t0, 2.0, M2)]), 1)
    t = np.arange(len(b.torque_applied)) * STEP
    tau = t - t0 - delay
    if lag > 0:
        expect = np.where(tau > 0, M1 + (M2 - M1) * (1 - np.exp(-np.maximum(tau, 0) / lag)), M1)
    else:
        expect = np.where(tau >= -1e-12, M2, M1)
    assert np.max(np.abs(b.torque_applied - expect)) < 1e-9


def test_engine_delay_must_be_a_whole_number_of_steps():
    m = DrivetrainModel(Params(engine_delay=0.0155), 'series')
    with pytest.raises(ParameterError, match=r'engine_delay = 0.0155 s is not a whole number of 1 ms steps; '
                                             r'the nearest allowed values are 0.015 s and 0.016 s'):
        Plant(m, STEP)


MAP = dict(engine_speed_rpm=[600.0, 1200.0, 1800.0, 2100.0], engine_full_load_nm=[1000.0, 2400.0, 2400.0, 1500.0],
           engine_drag_nm=[-100.0, -150.0, -200.0, -250.0])


@pytest.mark.parametrize('v0', [0.5, 1.0])   # 1160 rpm (inside the map), 2320 rpm (beyond its end)
def test_engine_map_throttle_and_clamp(v0):
    m = DrivetrainModel(Params(**MAP), 'series')
    plant = Plant(m, STEP)
    plant.reset(plant.equilibrium(0.0, v0), 1.0, throttle0=True)
    b = plant.run(np.ones(500), 1, throttle=True)
    rpm = b.states[:, m.n] * 60 / (2 * np.pi)
    full = np.interp(rpm, MAP['engine_speed_rpm'], MAP['engine_full_load_nm'])
    np.testing.assert_allclose(b.torque_applied, full, rtol=1e-12)
    if v0 == 1.0:
        assert rpm.min() > 2100 and np.all(b.torque_applied == 1500.0)   # held at the governor's end
    # a torque request is clamped to [drag, full]
    plant.reset(plant.equilibrium(0.0, v0), -5000.0)
    b = plant.run(np.full(100, -5000.0), 1)
    rpm = b.states[:, m.n] * 60 / (2 * np.pi)
    np.testing.assert_allclose(b.torque_applied, np.interp(rpm, MAP['engine_speed_rpm'], MAP['engine_drag_nm']),
                               rtol=1e-12)


def test_paper_refuses_the_plant():
    with pytest.raises(ModelError, match=r"backlash = 0.01: the 'paper' model has no HIL plant"):
        DrivetrainModel(Params(backlash=0.01), 'paper')
    with pytest.raises(ModelError, match=r"engine_lag = 0.1: the 'paper' model"):
        DrivetrainModel(Params(engine_lag=0.1), 'paper')


def test_modes_are_those_of_the_play_closed():
    closed = DrivetrainModel(Params(), 'series').modes()
    with_play = DrivetrainModel(Params(backlash=0.01), 'series')
    assert [md.frequency_hz for md in with_play.modes()] == [md.frequency_hz for md in closed]
    assert with_play.nonlinear == ("backlash 0.01 rad at 'half_shafts'",)


# -- the runners -------------------------------------------------------------------------------

PLANT = dict(backlash=0.01, engine_lag=0.1, engine_delay=0.02)


def test_the_node_stepper_and_simulate_agree_bit_for_bit():
    from truck_drivetrain.manoeuvres import paper as paper_pulse
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import simulate
    from truck_drivetrain.stepper import Stepper
    p = Params(**PLANT)
    st = Stepper(p, Run(model='series', initial_speed=1.0, initial_torque=150.0, duration=0.0))
    prof = paper_pulse(150.0, 825.0)
    X, A, T = [], [], []
    for k in range(1000):
        M = float(prof(k / 100 + 1e-9))
        A.append(st.acceleration(M))
        T.append(st.torque_applied(M))
        X.append(st.x.copy())
        st.advance(M)
    r = simulate(Run(model='series', duration=10.0, initial_speed=1.0), params=p)
    assert np.array_equal(np.array(X), r.states)
    assert np.array_equal(np.array(A), r.acceleration)
    assert np.array_equal(np.array(T), r.torque)      # the delivered torque
    assert not np.array_equal(r.torque, r.commands)  # ... which is not the command


def test_refusals_where_the_run_is_assembled():
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import simulate
    from truck_drivetrain.stepper import Stepper
    with pytest.raises(ParameterError, match=r'engine_delay = 0.0205 s is not a whole number of 1 ms steps'):
        Stepper(Params(engine_delay=0.0205), Run(model='series', duration=0.0))
    with pytest.raises(ParameterError, match=r"backlash = 0.01: the 'paper' model has no HIL plant"):
        Stepper(Params(backlash=0.01), Run(model='paper', duration=0.0))
    with pytest.raises(ValueError, match=r"integrator = 'rk4' with the HIL plant \(backlash 0.01 rad"):
        simulate(Run(model='series', integrator='rk4', duration=1.0), params=Params(backlash=0.01))
    with pytest.raises(ParameterError, match=r'sensor_delay = 0.015 s is not a whole number of publish '
                                             r'periods of 10 ms; the nearest allowed values are 0.01 s and 0.02 s'):
        simulate(Run(model='series', duration=1.0), params=Params(sensors=True, sensor_delay=0.015))
    with pytest.raises(ModelError, match=r'Integrator takes the linear model only, not backlash 0.01 rad'):
        Integrator(DrivetrainModel(Params(backlash=0.01), 'series'))


def test_run_time_changes_of_the_plant_are_validated_and_carry_the_state():
    from truck_drivetrain.run import Run
    from truck_drivetrain.stepper import Stepper
    st = Stepper(Params(), Run(model='series', initial_speed=1.0, duration=0.0))
    for _ in range(10):
        st.advance(500.0)
    x = st.x.copy()
    st.apply(st.candidate({'backlash': 0.01, 'engine_lag': 0.1}))
    assert np.array_equal(st.x, x) and st.plant is not None and st.plant.z[-1] == 500.0
    st.advance(500.0)
    with pytest.raises(ParameterError, match=r"'backlash' = -0.1; must be >= 0"):
        st.candidate({'backlash': -0.1})
    with pytest.raises(ParameterError, match=r'engine map lists of unequal length'):
        st.candidate({'engine_speed_rpm': [1000.0, 2000.0]})
    st.apply(st.candidate({'backlash': 0.0, 'engine_lag': 0.0}))
    assert st.plant is None
    st.advance(500.0)


def test_sweep_takes_the_plant_one_set_at_a_time_and_sensitivity_refuses_it():
    from truck_drivetrain import sweep
    from truck_drivetrain.manoeuvres import step
    from truck_drivetrain.run import Run
    from truck_drivetrain.sensitivity import sensitivity
    from truck_drivetrain.simulation import simulate
    # a tip-out to engine braking: the play opens, and the sweep's a is the plant's
    scenario = Run(model='series', manoeuvre=step(1.0, 150.0, -200.0), duration=3.0)
    cols = {'backlash': np.array([0.0, 0.01]), 'engine_lag': np.array([0.05, 0.05])}
    res = sweep.simulate_batch({**Params().as_dict(), **cols}, scenario)
    for k, bl in enumerate((0.0, 0.01)):
        r = simulate(scenario, params=Params(backlash=bl, engine_lag=0.05))
        np.testing.assert_allclose(res['a'][k], r.acceleration, rtol=0, atol=1e-12)
    with pytest.raises(ParameterError, match=r"backlash = 0.01: the 'paper' model has no HIL plant"):
        sweep.run_sweep({'backlash': np.array([0.01])}, run=Run(duration=1.0))
    # across contact changes the sensitivity is refused, naming them
    with pytest.raises(ParameterError, match=r'sensitivity across contact changes of the backlash is not '
                                             r'implemented .*: the play opens or closes 3 time\(s\) along this '
                                             r'run, first at t = 1.209 s'):
        sensitivity('c_s', [14300.0], params=Params(backlash=0.01), run=scenario)


def _config(tmp_path, **values):
    import yaml
    doc = yaml.safe_load(open('config/truck.yaml'))
    doc['/**']['ros__parameters'].update(values)
    path = tmp_path / 'plant.yaml'
    path.write_text(yaml.safe_dump(doc))
    return str(path)


def _cli(*args):
    import subprocess
    import sys
    return subprocess.run([sys.executable, '-m', 'truck_drivetrain', *args], capture_output=True, text=True,
                          timeout=600)


def test_modes_says_it_reports_the_play_closed(tmp_path):
    r = _cli('modes', '--model', 'series', '--config', _config(tmp_path, backlash=0.01))
    assert r.returncode == 0, r.stderr
    assert "contact state: play closed (backlash 0.01 rad at 'half_shafts'" in r.stdout


def test_analyse_warns_when_the_play_opened(tmp_path):
    csv = tmp_path / 'tip.csv'
    csv.write_text('time_s,torque_nm\n0,150\n2,150\n2,-200\n5,-200\n5,825\n12,825\n')
    cfg = _config(tmp_path, backlash=0.01)
    bag = tmp_path / 'tip.mcap'
    r = _cli('simulate', '--model', 'series', '--config', cfg, '--profile', str(csv), '--duration', '12',
             '--initial-speed', '1', '--out', str(bag))
    assert r.returncode == 0, r.stderr
    r = _cli('analyse', str(bag), '--segment', '256', '--no-plots', '--out', str(tmp_path / 'an'))
    assert r.returncode == 0, r.stderr
    assert 'the backlash play opened during the analysed window' in r.stderr
    assert 'the model FRF is the play-closed one' in r.stderr


def test_sensors_edge_count_noise_and_blocks():
    from truck_drivetrain.sensors import Sensors, edge_count_speed
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import simulate
    p = Params(wheel_speed_teeth=60, engine_speed_teeth=8, sensors=True)
    r = simulate(Run(model='series', duration=10.0, initial_speed=1.0), params=p)
    m = r.model
    s = Sensors(p, 100.0)
    w, f = m.wheel, m.flywheel
    meas = s.measure(r.stamps_ns, r.states[:, w], r.states[:, f], r.states[:, m.n + w], r.states[:, m.n + f],
                     r.acceleration)
    q = r.states[:, w]
    expect = (np.floor(q[1:] * 60 / (2 * np.pi)) - np.floor(q[:-1] * 60 / (2 * np.pi))) * (2 * np.pi / (60 * 0.01))
    assert np.array_equal(meas.wheel_speed[1:], expect)                      # exactly the edge count
    assert np.array_equal(meas.wheel_speed[1:], edge_count_speed(q[1:], q[:-1], 60, 0.01))
    assert len(np.unique(np.round(meas.wheel_speed[1:] / (2 * np.pi / 0.6)))) > 1   # quantised, not constant
    # noise: the std within 5 % over 10,000 samples, and the same whatever the blocks
    pn = Params(sensors=True, sensor_noise_rad_s=0.2, accel_noise=0.05, seed=3)
    N = 10000
    zero = np.zeros(N)
    one = Sensors(pn, 100.0).measure(np.arange(N) * 10_000_000, zero, zero, zero, zero, zero)
    assert abs(np.std(one.wheel_speed) / 0.2 - 1) < 0.05 and abs(np.std(one.engine_speed) / 0.2 - 1) < 0.05
    assert abs(np.std(one.acceleration) / 0.05 - 1) < 0.05
    blocks = Sensors(pn, 100.0)
    parts = [blocks.measure(np.arange(a, b) * 10_000_000, zero[a:b], zero[a:b], zero[a:b], zero[a:b], zero[a:b])
             for a, b in ((0, 1), (1, 777), (777, N))]
    assert np.array_equal(np.concatenate([x.wheel_speed for x in parts]), one.wheel_speed)
    # delay: the measurement published now is the one taken 3 periods ago, stamped then
    d = Sensors(Params(sensors=True, sensor_delay=0.03), 100.0)
    out = d.measure(np.arange(10) * 10_000_000, zero[:10], zero[:10], np.arange(10.0), zero[:10], zero[:10])
    assert list(out.stamps_ns) == [k * 10_000_000 for k in range(7)] and list(out.wheel_speed) == list(range(7))


def test_simulate_records_the_sensors_and_the_backlash(tmp_path):
    from mcap_ros2.reader import read_ros2_messages
    from truck_drivetrain.run import Run
    from truck_drivetrain.simulation import record
    p = Params(backlash=0.01, wheel_speed_teeth=60, sensors=True, sensor_delay=0.02)
    record(Run(model='series', duration=2.0, initial_speed=1.0), tmp_path / 'r.mcap', params=p, progress=False)
    got = {}
    for msg in read_ros2_messages(str(tmp_path / 'r.mcap')):
        got.setdefault(msg.channel.topic, []).append(msg)
    assert len(got['/sensors/speeds']) == 198 and len(got['/sensors/acceleration']) == 198
    first = got['/sensors/speeds'][0]
    assert first.log_time_ns == 0 and first.ros_msg.header.stamp.sec == 0   # stamped when measured
    bl = got['/drivetrain/backlash'][0].ros_msg
    assert bl.name == ['half_shafts', 'play_open'] and bl.position[0] < -0.005 and bl.position[1] == 0.0


def test_the_node_gate_passes_a_throttle_to_the_engine_map():
    from truck_drivetrain.command_input import THROTTLE, TORQUE, CommandGate
    from truck_drivetrain.run import Run
    from truck_drivetrain.stepper import Stepper
    p = Params(**MAP)
    st = Stepper(p, Run(model='series', initial_speed=0.5, initial_torque=0.0, duration=0.0))
    gate = CommandGate(p.M_emin, p.M_emax, (0.0, p.M_emax), 0.0, 0.0)
    gate.offer(THROTTLE, 1.0, 0)
    M_e, _ = gate.current(0)
    assert gate.throttle == 1.0 and M_e == p.M_emax     # the gate's own mapping, as before
    rpm = st.x[st.n] * 60 / (2 * np.pi)
    full = np.interp(rpm, MAP['engine_speed_rpm'], MAP['engine_full_load_nm'])
    assert st.torque_applied(M_e, gate.throttle) == pytest.approx(full, rel=1e-12)
    st.advance(M_e, gate.throttle)
    gate.offer(TORQUE, 300.0, 10_000_000)
    assert gate.throttle is None and st.torque_applied(300.0, gate.throttle) == 300.0


@pytest.mark.parametrize('plant,name', [({'engine_lag': 0.1, 'engine_delay': 0.02}, 'engine_lag'),
                                        ({'engine_lag': 0.1, 'engine_delay': 0.02}, 'c_s'),
                                        ({'backlash': 0.01, 'engine_lag': 0.05}, 'k_u')])
def test_sensitivity_through_the_plant_agrees_with_finite_differences(plant, name):
    from truck_drivetrain.run import Run
    from truck_drivetrain.sensitivity import sensitivity
    from truck_drivetrain.sweep import simulate_batch
    sc = Run(model='series', duration=12.0)     # the paper pulse: the play stays closed
    params = Params(**plant, k_u=100.0)
    value = getattr(params, name)
    r = sensitivity(name, [value], params=params, run=sc)
    vals = params.as_dict()
    d = 1e-5 * value   # central differences converge to S as d falls (1e-2: 0.8, 1e-4: 1.4e-4, 1e-5: 4e-5 of max|S|)
    ap, am = (simulate_batch({**vals, name: np.array([value + e])}, sc)['a'][0] for e in (d, -d))
    fd = (ap - am) / (2 * d)
    S = r.sensitivity[0]
    assert np.max(np.abs(S)) > 0
    assert np.max(np.abs(S - fd)) < 1e-3 * np.max(np.abs(S)), np.max(np.abs(S - fd)) / np.max(np.abs(S))


def test_sensitivity_with_the_plant_off_is_the_linear_one():
    from truck_drivetrain.plant import plant_sensitivity
    from truck_drivetrain.run import Run
    from truck_drivetrain.sensitivity import sensitivity
    sc = Run(model='series', duration=10.0)
    lin = sensitivity('c_s', [14300.0], run=sc).sensitivity[0]
    _, S = plant_sensitivity(Params().as_dict(), 'c_s', 'series', sc)
    assert np.max(np.abs(S - lin)) < 1e-8 * np.max(np.abs(lin))


def test_the_play_closed_throughout_makes_a_independent_of_the_backlash():
    # closed all along, the play only shifts the gearbox side's angles: ∂a/∂backlash = 0, as a
    # finite difference over a 10 % change of the play shows
    from truck_drivetrain.run import Run
    from truck_drivetrain.sensitivity import sensitivity
    from truck_drivetrain.sweep import simulate_batch
    sc = Run(model='series', duration=12.0)
    params = Params(backlash=0.01)
    S = sensitivity('backlash', [0.01], params=params, run=sc).sensitivity[0]
    a = simulate_batch({**params.as_dict(), 'backlash': np.array([0.009, 0.011])}, sc)['a']
    assert np.max(np.abs(S)) < 1e-8 and np.max(np.abs(a[1] - a[0])) / 0.002 < 1e-6
