"""`truck-drivetrain drive`: a drive over DDS (simulator, driver, amt_controller, comfort_monitor) in lockstep.

The same processes as ``launch/drive.launch.py``, for a pip install where
there is no ``ros2 launch``: each is ``truck-drivetrain run NAME --ros-args
...`` in a child process (commands/hil.py's supervisor). :func:`drive_set`
is the one definition of the set.

Wiring (docs/drivetrain_control.md)::

    driver --driver/pedal--> amt_controller --gearbox/command, clutch/command, engine/torque--> simulator
      |  ^                                                                                       |
      |  `------------- sensors/speeds, drivetrain/gearbox <-------------------------------------'
      `--brake/command, road/grade--> simulator
    comfort_monitor <-- vehicle/acceleration, drivetrain/{gearbox,joint_states,clutch}

With ``--comfort`` the AMT's torque goes to ``driver/torque`` and
comfort_controller commands ``engine/torque``. In lockstep every node
pairs the n-th sample with the n-th input, and the simulator ticks on a
complete set only (``pair_inputs``: the torque, the clutch, the gear, the
brake and the grade of that tick; DDS keeps no order across topics), so
two drives are the same to the bit. The simulator has the service brake
(:data:`BRAKE_TORQUE_NM`) the driver's stop needs.

Writes into ``--out DIR``: ``drive.mcap`` (the simulator's record),
``shifts.csv`` (:func:`truck_drivetrain.comfort.shift_metrics` on the
record, one row per shift and launch), ``shifts.png``
(:func:`truck_drivetrain.plots.shift_figure`) and ``report.json`` (the
speed error outside the shifts, the table's summary, the exit codes).

Exit codes: 0 the drive ran and was reported; 1 a process failed; 2 bad input.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from .hil import PUBLISH_RATE, HilProcess, _supervise, controller_settings

__all__ = ['drive_set', 'read_drive', 'report', 'register', 'run', 'PAIRED_INPUTS']

#: What a lockstep tick of the drive takes beside its torque, one message each (the simulator's pair_inputs).
PAIRED_INPUTS = 'clutch,gear,brake,grade'
#: comfort_controller through launch and shifts (docs/comfort.md): the clutch's slip read from drivetrain/clutch
#: (the simulator's, what a TCU sends an engine ECU), slipping above 0.5 rad/s and locked again below 0.05 rad/s;
#: the damping faded over 0.3 s, the request's rise after lock limited to 500 N·m/s for 1 s.
COMFORT_THROUGH_SHIFTS = {'clutch_state': True, 'slip_threshold': 0.5, 'lock_threshold': 0.05, 'fade_time': 0.3,
                          'recovery_time': 1.0, 'recovery_rate': 500.0}
#: ... and the engagement after a gear change matched (docs/comfort.md): the AMT's clutch command through
#: comfort_controller, capped so that the clutch carries the torque asked for before the change, and the
#: engine torque brought to the clutch's as the slip decays at match_gain, 1/s (the inertia and the capacity
#: are the truck's: :func:`drive_set`).
COMFORT_ENGAGEMENT = {'clutch_command': True, 'match_gain': 10.0, 'engage_fraction': 0.7, 'match_rate': 1000.0}
#: The service brake the drive's simulator has (N·m at the wheels: 40 kN at r_d 0.5 m, 2 m/s² on the
#: 18.9 t truck), which the driver's stop needs; config/amt12.yaml leaves it off.
BRAKE_TORQUE_NM = 20000.0


def _default_params_file() -> str:
    return str(Path(__file__).resolve().parents[2] / 'config' / 'amt12.yaml')


def drive_set(record_path: str, duration: float, profile: str = 'builtin', comfort: bool = False,
              params_file: str | None = None) -> list[HilProcess]:
    """The drive's processes in start order: simulator, comfort_monitor, [comfort_controller], amt_controller, driver.

    Parameters
    ----------
    record_path : str
        MCAP file the simulator records to.
    duration : float
        Simulated time after which the simulator stops, s.
    profile : str
        ``builtin`` or a speed CSV ``time_s,speed_mps[,grade_rad]`` for the driver.
    comfort : bool
        comfort_controller between the AMT and the engine.
    params_file : str, optional
        The truck (ROS 2 params YAML); default config/amt12.yaml.
    """
    truck = params_file or _default_params_file()
    # the AMT and the driver take what they need of the truck as parameters of their own (rcl's params
    # file reader refuses a list that mixes 1 and 1.27, as amt12.yaml's tables do)
    know = truck_parameters(truck)
    amt_truck = {k: know[k] for k in ('gearbox_i1', 'gearbox_i2', 'gearbox_i3', 'i4')}
    procs = [
        HilProcess('simulator', {'model': 'series', 'clock_mode': 'lockstep', 'publish_rate': PUBLISH_RATE,
                                 'duration': float(duration), 'record_path': str(record_path),
                                 'sensors': True, 'brake_torque_nm': BRAKE_TORQUE_NM,
                                 'pair_inputs': PAIRED_INPUTS}, params_file=truck),
        HilProcess('comfort_monitor', {'sample_rate': PUBLISH_RATE}),
    ]
    amt_remaps = {}
    if comfort:
        # its damping at the engaged gear's ratio (the stage tables), held while the gear changes
        procs.append(HilProcess('comfort_controller', {'pair_driver': True, 'gearbox_state': True,
                                                       **controller_settings('series', truck), **amt_truck,
                                                       **COMFORT_THROUGH_SHIFTS, **COMFORT_ENGAGEMENT,
                                                       'engine_inertia': know['I_z'],
                                                       'clutch_capacity': know['clutch_torque_nm']}))
        amt_remaps['engine/torque'] = 'driver/torque'
        amt_remaps['clutch/command'] = 'driver/clutch'
    procs.append(HilProcess('amt_controller', {'pair_inputs': True, **amt_truck}, amt_remaps))
    procs.append(HilProcess('driver', {'profile': str(profile), 'pair_inputs': True, 'r_d': know['r_d']}))
    return procs


def truck_parameters(params_file: str) -> dict:
    """The truck's values the AMT, the driver and comfort_controller read (stage tables as lists of floats,
    ``i4``, ``r_d``, the flywheel's ``I_z`` and the clutch's capacity ``clutch_torque_nm``)."""
    from ..params import load_params
    p = load_params(params_file)
    return {'gearbox_i1': [float(v) for v in p.gearbox_i1], 'gearbox_i2': [float(v) for v in p.gearbox_i2],
            'gearbox_i3': [float(v) for v in p.gearbox_i3], 'i4': float(p.i4), 'r_d': float(p.r_d),
            'I_z': float(p.I_z), 'clutch_torque_nm': float(p.clutch_torque_nm)}


def _stamp(msg) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def read_drive(bag_path) -> dict:
    """The drive's signals from the simulator's record, on the stamps every one of them has (arrays, SI)."""
    import numpy as np

    from ..recording import BagReader
    with BagReader(bag_path) as bag:
        def joints(topic, fields):
            out = {}
            for _, _, m in bag.messages(topic):
                names = list(m.name)
                out[_stamp(m)] = [getattr(m, f)[names.index(j)] for j, f in fields]
            return out
        states = joints('/drivetrain/joint_states', (('flywheel', 'velocity'), ('wheel', 'velocity')))
        gear = joints('/drivetrain/gearbox', (('gear', 'position'), ('requested', 'position')))
        clutch = joints('/drivetrain/clutch', (('clutch', 'velocity'), ('clutch', 'effort')))
        acc = {_stamp(m): m.accel.linear.x for _, _, m in bag.messages('/vehicle/acceleration')}
    stamps = sorted(set(states) & set(gear) & set(clutch) & set(acc))
    arr = lambda d: np.array([d[s] for s in stamps], float)   # noqa: E731
    st, gb, cl = arr(states), arr(gear), arr(clutch)
    return {'t': np.array(stamps, np.int64) * 1e-9, 'w_e': st[:, 0], 'w_w': st[:, 1], 'gear': gb[:, 0],
            'requested': gb[:, 1], 'slip': cl[:, 0], 'clutch_torque': cl[:, 1], 'acc': arr(acc)}


def report(bag_path, out_dir, profile: str = 'builtin', params_file: str | None = None) -> dict:
    """shifts.csv, shifts.png and report.json in ``out_dir`` from the drive recorded in ``bag_path``; the report."""
    import numpy as np

    from .. import comfort
    from ..driver import builtin_drive, load_profile
    from ..params import load_params
    out_dir = Path(out_dir)
    sig = read_drive(bag_path)
    params = load_params(params_file or _default_params_file())
    rows = comfort.shift_metrics(sig['t'], sig['gear'], sig['w_e'], sig['w_w'], sig['acc'],
                                 requested=sig['requested'], clutch_slip=sig['slip'],
                                 clutch_torque=sig['clutch_torque'])
    comfort.write_shift_table(out_dir / 'shifts.csv', rows)
    from .. import plots
    fig = plots.shift_figure(sig['t'], sig['gear'], sig['w_e'], sig['acc'], clutch_slip=sig['slip'],
                             requested=sig['requested'], events=rows)
    fig.savefig(out_dir / 'shifts.png', dpi=110)
    prof = builtin_drive() if profile == 'builtin' else load_profile(profile)
    ref = np.array([prof.speed(t) for t in sig['t']])
    # outside the shifts: a gear engaged and none asked for that differs (the launch's slip included)
    outside = (sig['gear'] != 0) & (sig['gear'] == sig['requested'])
    err_kmh = (ref - sig['w_w'] * params.r_d)[outside] * 3.6
    done = [r for r in rows if r['complete']]
    shifts = [r for r in done if r['kind'] != 'launch']
    finite = lambda v: [x for x in v if isinstance(x, (int, float)) and math.isfinite(x)]  # noqa: E731
    jerk = finite([r['peak_jerk'] for r in shifts])
    times = finite([r['shift_time_s'] for r in shifts])
    rep = {'record': str(bag_path), 'samples': int(len(sig['t'])), 'duration_s': float(sig['t'][-1] - sig['t'][0]),
           'speed_rms_error_kmh': float(math.sqrt(np.mean(err_kmh ** 2))) if len(err_kmh) else float('nan'),
           'speed_max_error_kmh': float(np.max(np.abs(err_kmh))) if len(err_kmh) else float('nan'),
           'final_gear': int(sig['gear'][-1]),
           'events': [{k: (None if isinstance(v, float) and math.isnan(v) else
                           (v.item() if hasattr(v, 'item') else v)) for k, v in r.items()} for r in rows],
           'shifts': len(shifts), 'launches': sum(r['kind'] == 'launch' for r in done),
           'peak_jerk_max': max(jerk) if jerk else None,
           'peak_jerk_mean': float(np.mean(jerk)) if jerk else None,
           'shift_time_mean_s': float(np.mean(times)) if times else None}
    (out_dir / 'report.json').write_text(json.dumps(rep, indent=1, default=str))
    return rep


def register(sub):
    """Add the ``drive`` subcommand to ``sub`` (the CLI's subparsers)."""
    p = sub.add_parser('drive', help='a drive over DDS in lockstep: simulator (amt12), driver, amt_controller, '
                       'comfort_monitor; the per-shift table and figure',
                       description=__doc__.split('\n\n')[0])
    p.add_argument('--profile', default='builtin', metavar='SPEED.csv',
                   help="the speed profile (time_s,speed_mps[,grade_rad]); default the built-in drive "
                        '(0 -> 80 km/h -> stop over a 1 %% hill, 230 s)')
    p.add_argument('--comfort', action='store_true', help='comfort_controller between the AMT and the engine')
    p.add_argument('--params-file', metavar='YAML', default=None,
                   help='the truck (ROS 2 params YAML); default config/amt12.yaml')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help="simulated seconds (default: the profile's length)")
    p.add_argument('--out', required=True, metavar='DIR', help='directory for drive.mcap, shifts.csv, '
                   'shifts.png and report.json (created; must not hold a drive.mcap)')
    p.set_defaults(func=run)


def run(args) -> int:
    from ..cli import InputError
    from ..driver import DriverError, builtin_drive, load_profile
    profile = args.profile if args.profile == 'builtin' else str(Path(args.profile).resolve())
    try:
        prof = builtin_drive() if profile == 'builtin' else load_profile(profile)
    except (DriverError, OSError) as exc:
        raise InputError(f'--profile {args.profile}: {exc}') from None
    duration = prof.duration if args.duration is None else float(args.duration)
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f'--duration {duration!r}: expected a positive number of seconds')
    duration = round(duration * PUBLISH_RATE) / PUBLISH_RATE   # a whole number of publish periods
    params_file = str(Path(args.params_file).resolve()) if args.params_file else None
    if params_file and not Path(params_file).is_file():
        raise InputError(f'--params-file {args.params_file}: no such file')
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / 'drive.mcap'
    if bag.exists():
        raise InputError(f'--out {out}: {bag} exists already (the simulator never overwrites a recording)')
    procs = drive_set(str(bag.resolve()), duration, profile, args.comfort, params_file)
    code = _supervise(procs, str(bag))
    if code != 0:
        return code
    rep = report(bag, out, profile, params_file)
    from ..comfort import shift_table_text
    rows = [{k: (math.nan if v is None else v) for k, v in r.items()} for r in rep['events']]
    print(shift_table_text(rows) if rows else 'drive: no shift or launch in the record')
    print(f"drive: speed error outside the shifts {rep['speed_rms_error_kmh']:.3f} km/h r.m.s.; "
          f"{rep['shifts']} shifts, {rep['launches']} launches; wrote {out / 'report.json'}")
    return 0
