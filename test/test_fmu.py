"""The FMU (`truck-drivetrain fmu`): built into tmp_path, run by fmpy, held to `simulate`.

Each FMU run happens in a child Python of its own (as an importing tool's
session loads an FMU, and so that a crash in the FMU's binary cannot take
this test process with it); the child writes its results to an .npz that
the tests below read.
"""
import json
import os
import subprocess
import sys
import textwrap
import zipfile
from xml.etree import ElementTree as ET

import numpy as np
import pytest

fmpy = pytest.importorskip('fmpy', reason='fmpy (extras "test") runs the FMU')
pytest.importorskip('pythonfmu', reason='pythonfmu builds the FMU')

# the module's one child Python runs every FMU job in the first test's set-up: 100 s on a quiet
# machine, 210-300 s at load 17 (a compile of the kernels included); the limit is a hang guard
pytestmark = pytest.mark.timeout(900)

from truck_drivetrain.cli import main  # noqa: E402
from truck_drivetrain.fmu import build_fmu, fmi_name, fmi_unit  # noqa: E402
from truck_drivetrain.integrators import Integrator  # noqa: E402
from truck_drivetrain.model import DrivetrainModel  # noqa: E402
from truck_drivetrain.params import PARAM_SPECS, Params, load_params, runner_specs  # noqa: E402
from truck_drivetrain.manoeuvres import paper as paper_pulse  # noqa: E402
from truck_drivetrain.simulation import simulate  # noqa: E402

TIP_IN_AT = 1.0       # s: the series tip-in, 150 -> 825 N·m
TIP_IN_DURATION = 6.0  # s
C_S_CHANGED = 20000.0  # N·m/rad, a stiffer clutch through start_values
#: The HIL plant through start_values: 0.01 rad of play, a 0.1 s engine lag and 0.02 s delay
PLANT = {'backlash': 0.01, 'engine_lag': 0.1, 'engine_delay': 0.02}
RETUNE_AT = 650        # record (6.5 s, during the pulse) from which the retuned c_s acts
#: Modelica's CoupledClutches (examples/coupled_clutches.py), a variant of the user's own, by import path
EXAMPLES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'examples')
CLUTCHES = 'coupled_clutches:COUPLED_CLUTCHES'
CLUTCH_INPUTS = ('clutch1', 'clutch2', 'clutch3')
#: The built-in series truck with its friction clutch (a clutch of 1500 N·m), engaged at 0.3 from 1 s to 2 s
SERIES_CLUTCH = {'clutch_torque_nm': 1500.0}
#: The 12-speed truck (its clutch, its gearbox's tables), built with model 'series'
AMT12 = os.path.join(os.path.dirname(EXAMPLES), 'config', 'amt12.yaml')
#: A launch from rest (the clutch open, the engine spun up, the clutch closed slipping until it locks), then
#: a 1 -> 2 shift (torque down, clutch open, gear 2 asked for at 3.35 s, clutch closed, torque up): a profile
#: for simulate, the FMU's inputs the same numbers step by step
LAUNCH_SHIFT = """time_s,torque_nm,clutch,gear
0,150,0,1
0.5,150,0,
1.0,600,0.3,
2.0,600,1,
3.0,600,1,
3.2,0,1,
3.3,0,0,
3.35,0,0,2
4.35,0,0,
4.55,0,1,
4.75,600,1,
6.0,600,1,
"""
#: amt12 with its service brake, rolling at 5 m/s: the road turns to a 1 % hill, then the brake goes on
BRAKE_NM, BRAKE_SPEED = 20000.0, 5.0
HILL_BRAKE = """time_s,torque_nm,brake,grade
0,150,0,0
0.5,150,0,0.01
1.0,150,0,0.01
1.5,150,0.5,0.01
3.0,150,0.5,0.01
"""
AMT12_OUT = ['clutch_slip', 'clutch_torque']
AMT12_INT_OUT = ['clutch_mode', 'gear_engaged', 'gear_requested']

# The FMU runs of the tests, in a child process. Inputs are fmpy signals
# (M_e steps at the paper's instants); each job stores its outputs or its error.
RUNNER = textwrap.dedent('''
    import json, sys, traceback
    import numpy as np
    import fmpy
    from fmpy import read_model_description, extract
    from fmpy.fmi2 import FMU2Slave

    jobs = json.loads(open(sys.argv[1]).read())
    out = {}
    OUT = ['a', 'wheel_angle', 'wheel_speed', 'engine_speed', 'M_e_applied']

    def signal(times, values, name):
        return np.array(list(zip(times, values)), dtype=[('time', float), (name, float)])

    for job in jobs:
        name, logs = job['name'], []
        try:
            if job.get('exact_loop'):
                # a master that sets M_e to the profile's values exactly (no interpolation)
                md = read_model_description(job['fmu'])
                vr = {v.name: v.valueReference for v in md.modelVariables}
                fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(job['fmu']),
                                modelIdentifier=md.coSimulation.modelIdentifier, instanceName='exact')
                if job.get('log'):   # the FMU's messages into this job's log, as simulate_fmu's logger has them
                    from ctypes import byref
                    from fmpy import calloc, free
                    from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                                           fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
                    from fmpy.logging import addLoggerProxy
                    callbacks = fmi2CallbackFunctions()
                    callbacks.logger = fmi2CallbackLoggerTYPE(lambda *a: logs.append(a[4]))
                    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
                    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
                    addLoggerProxy(byref(callbacks))
                    fmu.instantiate(callbacks=callbacks, loggingOn=True)
                else:
                    fmu.instantiate()
                fmu.setupExperiment(startTime=0.0)
                fmu.enterInitializationMode()
                torque = job['torque']
                inputs = job.get('inputs', {})   # the switching elements' inputs, step by step
                int_inputs = job.get('int_inputs', {})   # Integer ones (a gearbox's gear)
                fmu.setReal([vr['M_e']], [torque[0]])
                for key, column in inputs.items():
                    fmu.setReal([vr[key]], [column[0]])
                for key, column in int_inputs.items():
                    fmu.setInteger([vr[key]], [column[0]])
                fmu.exitInitializationMode()
                real_out = OUT + job.get('real_out', [])
                int_out = job.get('int_out', [])
                refs, irefs = [vr[n] for n in real_out], [vr[n] for n in int_out]
                rows, irows = [fmu.getReal(refs)], [fmu.getInteger(irefs) if irefs else []]
                h = job['interval']
                retune = job.get('retune')  # [k, name, value]: set a tunable parameter before step k
                for k in range(1, len(torque)):
                    if retune and k - 1 == retune[0]:
                        fmu.setReal([vr[retune[1]]], [retune[2]])
                    fmu.setReal([vr['M_e']], [torque[k - 1]])
                    for key, column in inputs.items():
                        fmu.setReal([vr[key]], [column[k - 1]])
                    for key, column in int_inputs.items():
                        fmu.setInteger([vr[key]], [column[k - 1]])
                    fmu.doStep(currentCommunicationPoint=(k - 1) * h, communicationStepSize=h)
                    rows.append(fmu.getReal(refs))
                    if irefs:
                        irows.append(fmu.getInteger(irefs))
                fmu.terminate()
                fmu.freeInstance()
                for key, column in zip(real_out, np.array(rows).T):
                    out[f'{name}:{key}'] = column
                for key, column in zip(int_out, np.array(irows).T):
                    out[f'{name}:{key}'] = column
            else:
                sig = job.get('input')
                inp = signal(*sig) if sig else None
                res = fmpy.simulate_fmu(job['fmu'], stop_time=job['stop'], output_interval=job['interval'],
                                        input=inp, output=OUT, start_values=job.get('start_values', {}),
                                        debug_logging=True, logger=lambda *a: logs.append(a[4]))
                for key in OUT + ['time']:
                    out[f'{name}:{key}'] = res[key]
        except Exception as exc:
            out[name + ':error'] = np.array(f'{type(exc).__name__}: {exc}')
        msgs = [m.decode('utf-8', 'replace') if isinstance(m, bytes) else str(m) for m in logs]
        out[name + ':log'] = np.array('\\n'.join(msgs))
    np.savez(sys.argv[2], **out)
    print('SAVED', flush=True)
''')


# One process loads, runs, frees and re-loads the FMU again and again (each cycle unzips it anew,
# so the master loads a new copy of the binary), refused instances among them (freed after the
# error, or left as fmpy leaves them), then exits. At its very end (an exit handler registered first runs last) it reads, in
# every loaded copy of the binary, the static shared_ptr pyState that exit() destroys before the
# copy's ELF destructor writes to it: it must be empty by then (docs/fmu.md, fault 3).
CYCLES = textwrap.dedent("""
    import atexit, ctypes, gc, json, shutil, struct, sys
    from pathlib import Path
    import fmpy
    import pythonfmu
    from fmpy import read_model_description, extract
    from fmpy.fmi2 import FMU2Slave

    def elf_symbol(path, name):
        # st_value of a .symtab symbol in an ELF64 little-endian shared object
        data = Path(path).read_bytes()
        shoff, = struct.unpack_from('<Q', data, 0x28)
        shentsize, shnum = struct.unpack_from('<HH', data, 0x3A)
        sections = [struct.unpack_from('<IIQQQQIIQQ', data, shoff + k * shentsize) for k in range(shnum)]
        for _, kind, _, _, off, size, link, _, _, entsize in sections:
            if kind == 2:                                   # SHT_SYMTAB
                strtab = sections[link][4]
                for e in range(off, off + size, entsize):
                    st_name, _, _, _, value, _ = struct.unpack_from('<IBBHQQ', data, e)
                    if data[strtab + st_name:data.index(b'\\0', strtab + st_name)] == name:
                        return value
        raise LookupError(name)

    def check_pystate():
        # runs after truck_drivetrain.fmu's own exit handler, before exit() destroys anything
        binary = Path(pythonfmu.__file__).parent / 'resources/binaries/linux64/libpythonfmu-export.so'
        offset = elf_symbol(binary, b'_ZN12_GLOBAL__N_17pyStateE')
        bases = {}
        for line in open('/proc/self/maps'):
            fields = line.split(maxsplit=5)
            if len(fields) == 6 and '/binaries/linux64/TruckDrivetrain.so' in fields[5] and int(fields[2], 16) == 0:
                bases.setdefault(fields[5].strip(), int(fields[0].split('-')[0], 16))
        live = sum(any(ctypes.c_void_p.from_address(b + offset + 8 * i).value for i in (0, 1))
                   for b in bases.values())
        print(f'COPIES {len(bases)} LIVE {live}', flush=True)

    atexit.register(check_pystate)
    fmu_path, n = sys.argv[1], int(sys.argv[2])
    md = read_model_description(fmu_path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    OUT = [vr[k] for k in ('a', 'wheel_angle', 'wheel_speed', 'engine_speed')]
    runs, refused, simulated = [], 0, 0
    for k in range(n):
        if k % 10 == 0:     # fmpy's own cycle: unzip, load, instantiate, run, free, delete
            res = fmpy.simulate_fmu(fmu_path, stop_time=0.1, output_interval=0.01)
            simulated += len(res) == 11
            continue
        if k % 10 == 5:     # refused there: fmpy neither frees the instance nor unloads the copy
            try:
                fmpy.simulate_fmu(fmu_path, stop_time=0.1, output_interval=0.01, start_values={'c_s': -1.0})
            except Exception:
                refused += 1
            continue
        unzipped = extract(fmu_path)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier='TruckDrivetrain',
                        instanceName=f'cycle{k}')
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        if k % 5 == 1:      # refused, collected, then freed: the binary's destructor touches it again
            fmu.setReal([vr['c_s']], [-1.0])
            try:
                fmu.exitInitializationMode()
            except Exception:
                refused += 1
            gc.collect()
        else:
            fmu.setReal([vr['M_e']], [825.0])
            fmu.exitInitializationMode()
            for j in range(10):
                fmu.doStep(currentCommunicationPoint=j * 0.01, communicationStepSize=0.01)
            runs.append(fmu.getReal(OUT))
            fmu.terminate()
        fmu.freeInstance()
        shutil.rmtree(unzipped, ignore_errors=True)
    print(json.dumps({'refused': refused, 'simulated': simulated, 'runs': len(runs),
                      'identical': all(r == runs[0] for r in runs)}), flush=True)
""")


@pytest.fixture(scope='module')
def fmus(tmp_path_factory):
    folder = tmp_path_factory.mktemp('fmu')
    paper = build_fmu(folder / 'TRUCK.fmu')
    series = build_fmu(folder / 'TRUCK_series.fmu', variant='series')
    sys.path.insert(0, EXAMPLES)   # the variant's module, importable here as in the FMU's children
    try:
        clutches = build_fmu(folder / 'CLUTCHES.fmu', variant=CLUTCHES)
    finally:
        sys.path.remove(EXAMPLES)
    series_clutch = build_fmu(folder / 'SERIES_CLUTCH.fmu', params=Params(**SERIES_CLUTCH), variant='series')
    amt12 = build_fmu(folder / 'AMT12.fmu', params=load_params(AMT12), variant='series')
    braked = build_fmu(folder / 'AMT12_BRAKE.fmu', params=load_params(AMT12).replace(brake_torque_nm=BRAKE_NM),
                       variant='series', initial_speed=BRAKE_SPEED)
    return {'paper': paper, 'series': series, 'clutches': clutches, 'series_clutch': series_clutch,
            'amt12': amt12, 'braked': braked, 'folder': folder}


def _series_clutch_reference():
    """simulate's tip-in of the series truck with its clutch opened to 0.3 from 1 s to 2 s, and that input."""
    from truck_drivetrain import manoeuvres as mv
    from truck_drivetrain.run import Run
    run = Run(model='series', duration=3.0, step=0.001, rate=1000.0, manoeuvre=mv.tip_in(0.5, 150.0, 825.0),
              inputs={'clutch': mv.tip_in_out(1.0, 2.0, 1.0, 0.3)})
    return simulate(run, params=Params(**SERIES_CLUTCH)), run.element_inputs(('clutch',))


def _amt12_reference(folder):
    """simulate's launch and 1 -> 2 shift of amt12 (LAUNCH_SHIFT at 1 ms), and its inputs step by step."""
    from truck_drivetrain.manoeuvres import from_csv, profile_inputs
    from truck_drivetrain.run import Run
    csv = folder / 'launch_shift.csv'
    csv.write_text(LAUNCH_SHIFT)
    run = Run(model='series', duration=6.0, step=0.001, rate=1000.0, manoeuvre=from_csv(csv),
              inputs=profile_inputs(csv))
    return simulate(run, params=load_params(AMT12)), run.element_inputs(('clutch', 'gear'))


def _hill_brake_reference(folder):
    """simulate's amt12 with its brake on the hill (HILL_BRAKE at 1 ms), and the brake and grade inputs."""
    from truck_drivetrain.manoeuvres import from_csv, profile_inputs
    from truck_drivetrain.run import Run
    csv = folder / 'hill_brake.csv'
    csv.write_text(HILL_BRAKE)
    run = Run(model='series', duration=3.0, step=0.001, rate=1000.0, manoeuvre=from_csv(csv),
              inputs=profile_inputs(csv), initial_speed=BRAKE_SPEED)
    return (simulate(run, params=load_params(AMT12).replace(brake_torque_nm=BRAKE_NM)),
            run.element_inputs(('brake', 'grade')))


def _clutch_reference():
    """simulate's run of the coupled clutches from the equilibrium (the FMU's start), and its inputs."""
    sys.path.insert(0, EXAMPLES)
    try:
        import coupled_clutches as cc
    finally:
        sys.path.remove(EXAMPLES)
    run = cc.run().replace(initial_state=None)
    return simulate(run), run.element_inputs(CLUTCH_INPUTS)


@pytest.fixture(scope='module')
def runs(fmus):
    """Every FMU run, in one child Python; returns (job name, key) -> array or str."""
    p = Params()
    pulse = ([0.0, 5.0, 5.0, 8.0, 8.0, 40.96], [p.M_emin, p.M_emin, p.M_emax, p.M_emax, p.M_emin, p.M_emin])
    tip_in = ([0.0, TIP_IN_AT, TIP_IN_AT, TIP_IN_DURATION], [p.M_emin, p.M_emin, p.M_emax, p.M_emax])
    throttle = ([0.0, 5.0, 5.0, 8.0, 8.0, 40.96], [0.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    ref_torque = simulate(duration=40.96).torque
    paper, series, clutches = str(fmus['paper']), str(fmus['series']), str(fmus['clutches'])
    clutch_ref, clutch_u = _clutch_reference()
    sc_ref, sc_u = _series_clutch_reference()
    amt_ref, amt_u = _amt12_reference(fmus['folder'])
    amt12 = str(fmus['amt12'])
    hb_ref, hb_u = _hill_brake_reference(fmus['folder'])
    n_short = 101   # 0.1 s at 1 ms: a gear out of range asked for at 0.05 s, a NaN clutch at 0.03 s
    short = {'fmu': amt12, 'exact_loop': True, 'interval': 0.001, 'log': True, 'torque': [150.0] * n_short}
    jobs = [
        {'name': 'paper', 'fmu': paper, 'stop': 40.96, 'interval': 0.01, 'input': [*pulse, 'M_e']},
        {'name': 'series', 'fmu': series, 'stop': TIP_IN_DURATION, 'interval': 0.01,
         'input': [*tip_in, 'M_e']},
        {'name': 'c_s', 'fmu': paper, 'stop': 40.96, 'interval': 0.01, 'input': [*pulse, 'M_e'],
         'start_values': {'c_s': C_S_CHANGED}},
        {'name': 'throttle', 'fmu': paper, 'stop': 40.96, 'interval': 0.01,
         'input': [*throttle, 'throttle'], 'start_values': {'use_throttle': True}},
        {'name': 'coarse', 'fmu': paper, 'stop': 40.0, 'interval': 0.05, 'input': [*pulse, 'M_e']},
        {'name': 'exact', 'fmu': paper, 'exact_loop': True, 'interval': 0.01,
         'torque': ref_torque.tolist()},
        {'name': 'retune', 'fmu': paper, 'exact_loop': True, 'interval': 0.01,
         'torque': ref_torque.tolist(), 'retune': [RETUNE_AT, 'c_s', C_S_CHANGED]},
        {'name': 'plant', 'fmu': series, 'stop': TIP_IN_DURATION, 'interval': 0.01,
         'input': [*tip_in, 'M_e'], 'start_values': PLANT},
        {'name': 'bad_model', 'fmu': paper, 'stop': 0.1, 'interval': 0.01,
         'start_values': {'model': 'bogus'}},
        {'name': 'bad_step', 'fmu': paper, 'stop': 0.1, 'interval': 0.0015},
        {'name': 'unstable', 'fmu': series, 'stop': 0.1, 'interval': 0.01,
         'start_values': {'integrator': 'rk4', 'step': 0.002}},
        {'name': 'bad_param', 'fmu': paper, 'stop': 0.1, 'interval': 0.01,
         'start_values': {'c_s': -1.0}},
        {'name': 'clutches', 'fmu': clutches, 'exact_loop': True, 'interval': 0.001,
         'torque': clutch_ref.torque.tolist(),
         'inputs': {n: clutch_u[k, :len(clutch_ref.torque)].tolist() for k, n in enumerate(CLUTCH_INPUTS)}},
        {'name': 'clutches_rk4', 'fmu': clutches, 'stop': 0.1, 'interval': 0.001,
         'start_values': {'integrator': 'rk4'}},
        {'name': 'series_clutch', 'fmu': str(fmus['series_clutch']), 'exact_loop': True, 'interval': 0.001,
         'torque': sc_ref.torque.tolist(), 'inputs': {'clutch': sc_u[0, :len(sc_ref.torque)].tolist()}},
        {'name': 'clutch_on_later', 'fmu': series, 'stop': 0.1, 'interval': 0.01,
         'start_values': {'clutch_torque_nm': 1500.0}},
        {'name': 'amt12', 'fmu': amt12, 'exact_loop': True, 'interval': 0.001, 'torque': amt_ref.torque.tolist(),
         'inputs': {'clutch': amt_u[0, :len(amt_ref.torque)].tolist()},
         'int_inputs': {'gear': amt_u[1, :len(amt_ref.torque)].astype(int).tolist()},
         'real_out': AMT12_OUT, 'int_out': AMT12_INT_OUT},
        {'name': 'hill_brake', 'fmu': str(fmus['braked']), 'exact_loop': True, 'interval': 0.001,
         'torque': hb_ref.torque.tolist(),
         'inputs': {k: hb_u[i, :len(hb_ref.torque)].tolist() for i, k in enumerate(('brake', 'grade'))},
         'real_out': ['brake_slip', 'brake_torque'], 'int_out': ['brake_mode', 'clutch_mode', 'gear_engaged']},
        {'name': 'bad_gear', **short, 'int_inputs': {'gear': [1] * 50 + [13] * (n_short - 50)}},
        {'name': 'nan_clutch', **short, 'inputs': {'clutch': [1.0] * 30 + [float('nan')] * (n_short - 30)}},
        {'name': 'bad_count', 'fmu': amt12, 'stop': 0.1, 'interval': 0.01, 'start_values': {'gearbox_gears': 13}},
        {'name': 'bad_ratio', 'fmu': amt12, 'stop': 0.1, 'interval': 0.01,
         'start_values': {'gearbox_i2[3]': -1.0}},
        {'name': 'gear_start', 'fmu': amt12, 'stop': 0.1, 'interval': 0.01, 'start_values': {'gear_start': 13}},
    ]
    folder = fmus['folder']
    (folder / 'runner.py').write_text(RUNNER)
    results = {}
    for job in jobs:
        # One FMU instance per process, as an importing tool's session has (and a crash in
        # the FMU's binary then names its job); the test below runs many in one process.
        (folder / 'job.json').write_text(json.dumps([job]))
        proc = subprocess.run([sys.executable, str(folder / 'runner.py'), str(folder / 'job.json'),
                               str(folder / 'out.npz')], capture_output=True, text=True, timeout=300,
                              env={**os.environ, 'PYTHONPATH': os.pathsep.join(
                                  filter(None, [EXAMPLES, os.environ.get('PYTHONPATH')]))})
        assert proc.returncode == 0, f"fmpy child for {job['name']} failed ({proc.returncode}):\n" \
                                     f'{proc.stdout[-500:]}\n{proc.stderr[-3000:]}'
        with np.load(folder / 'out.npz') as z:
            results.update({tuple(k.split(':', 1)): (z[k].item() if z[k].dtype.kind == 'U' else z[k])
                            for k in z.files})
    return results


def _no_error(runs, job):
    assert (job, 'error') not in runs, f"{job}: {runs[(job, 'error')]}\n{runs[(job, 'log')]}"


def _assert_matches(fmu_a, ref_a, what):
    n = len(ref_a)
    peak = np.max(np.abs(ref_a))
    worst = np.max(np.abs(fmu_a[:n] - ref_a))
    assert worst <= 1e-9 * peak, f'{what}: FMU differs from simulate by {worst:.3g} (peak {peak:.3g})'


def test_paper_scenario_through_fmpy_matches_simulate_sample_for_sample(runs):
    _no_error(runs, 'paper')
    ref = simulate(duration=40.96)
    t = runs[('paper', 'time')]
    assert len(t) == 4097 and t[0] == 0.0 and np.isclose(t[-1], 40.96)
    _assert_matches(runs[('paper', 'a')], ref.acceleration, 'a')
    _assert_matches(runs[('paper', 'wheel_angle')], ref.wheel_angle, 'wheel_angle')
    m = ref.model
    _assert_matches(runs[('paper', 'wheel_speed')], ref.velocities[:, m.wheel], 'wheel_speed')
    _assert_matches(runs[('paper', 'engine_speed')], ref.velocities[:, m.flywheel], 'engine_speed')


def test_the_hil_plant_through_fmpy_matches_simulate_with_the_plant(runs):
    _no_error(runs, 'plant')
    p = Params().replace(**PLANT)
    ref = simulate(model='series', duration=TIP_IN_DURATION, params=p,
                   manoeuvre=paper_pulse(p.M_emin, p.M_emax, t_on=TIP_IN_AT, t_off=1e6))
    _assert_matches(runs[('plant', 'a')], ref.acceleration, 'plant a')
    _assert_matches(runs[('plant', 'M_e_applied')], ref.torque, 'plant delivered torque')
    _assert_matches(runs[('plant', 'wheel_speed')], ref.velocities[:, ref.model.wheel], 'plant wheel_speed')
    # the lag and the delay are on: the delivered torque rises late and slowly after the tip-in
    k = int(round((TIP_IN_AT + 0.02 + 0.1) * 100))
    assert ref.torque[k] == pytest.approx(p.M_emin + (p.M_emax - p.M_emin) * (1 - np.exp(-1)), rel=1e-3)


def test_series_tip_in_through_fmpy_matches_simulate(runs):
    _no_error(runs, 'series')
    p = Params()
    ref = simulate(model='series', duration=TIP_IN_DURATION,
                   manoeuvre=paper_pulse(p.M_emin, p.M_emax, t_on=TIP_IN_AT, t_off=1e6))
    _assert_matches(runs[('series', 'a')], ref.acceleration, 'series a')
    _assert_matches(runs[('series', 'wheel_speed')], ref.velocities[:, ref.model.wheel], 'series wheel_speed')
    # the truck rolls: the wheel turns on after the tip-in
    assert runs[('series', 'wheel_angle')][-1] > 1.0


def test_a_parameter_set_through_start_values_changes_the_run_as_simulate_says(runs):
    _no_error(runs, 'c_s')
    changed = simulate(params=Params().replace(c_s=C_S_CHANGED), duration=40.96)
    default = simulate(duration=40.96)
    _assert_matches(runs[('c_s', 'a')], changed.acceleration, 'c_s changed')
    peak = np.max(np.abs(default.acceleration))
    assert np.max(np.abs(runs[('c_s', 'a')][:4096] - default.acceleration)) > 1e-2 * peak


def test_throttle_input_with_use_throttle_drives_the_engine_like_M_e(runs):
    _no_error(runs, 'throttle')
    ref = simulate(duration=40.96)
    _assert_matches(runs[('throttle', 'a')], ref.acceleration, 'throttle')
    assert set(np.unique(runs[('throttle', 'M_e_applied')])) == {150.0, 825.0}


def test_communication_step_of_several_internal_steps_samples_the_same_run(runs):
    _no_error(runs, 'coarse')
    ref = simulate(duration=40.0, rate=20.0)
    _assert_matches(runs[('coarse', 'a')], ref.acceleration, '50 ms communication step')


def test_a_master_that_sets_M_e_exactly_gets_simulates_states_to_the_last_bit(runs):
    # fmpy's interpolated inputs carry ~1e-13 N·m of rounding; with exact inputs the FMU runs
    # simulate's compiled loop on the same numbers: the same states, bit for bit. Only a, one
    # dot product per sample here and one matrix product in simulate, may round differently.
    _no_error(runs, 'exact')
    ref = simulate(duration=40.96)
    m = ref.model
    assert np.array_equal(runs[('exact', 'wheel_angle')], ref.wheel_angle)
    assert np.array_equal(runs[('exact', 'wheel_speed')], ref.velocities[:, m.wheel])
    assert np.array_equal(runs[('exact', 'engine_speed')], ref.velocities[:, m.flywheel])
    a = runs[('exact', 'a')]
    assert np.max(np.abs(a - ref.acceleration)) <= 1e-11 * np.max(np.abs(ref.acceleration))


def test_a_tunable_parameter_set_between_steps_acts_from_the_next_step_on(runs):
    # The reference: the same Integrator on the default model up to RETUNE_AT, then on the
    # retuned one from the state reached (what a parameter change does in the simulator node).
    _no_error(runs, 'retune')
    ref = simulate(duration=40.96)
    spr = 10                                    # 1 ms steps per 10 ms record
    torque_steps = np.repeat(ref.torque, spr)
    before = DrivetrainModel(Params())
    after = DrivetrainModel(Params().replace(c_s=C_S_CHANGED))
    integ = Integrator(before, 'exact', 0.001)
    states1, _ = next(integ.run(before.equilibrium(ref.torque[0]), torque_steps[:RETUNE_AT * spr], spr,
                                block_records=RETUNE_AT))
    integ2 = Integrator(after, 'exact', 0.001)
    states2, _ = next(integ2.run(integ.final_state, torque_steps[RETUNE_AT * spr:], spr,
                                 block_records=len(ref.torque) - RETUNE_AT))
    wheel = np.concatenate([states1, states2])[:, before.wheel]
    assert np.array_equal(runs[('retune', 'wheel_angle')], wheel)
    a = np.concatenate([before.acceleration(states1, ref.torque[:RETUNE_AT]),
                        after.acceleration(states2, ref.torque[RETUNE_AT:])])
    # the FMU computed a at RETUNE_AT before the change, with the old model
    a[RETUNE_AT] = before.acceleration(states2[0], ref.torque[RETUNE_AT])
    _assert_matches(runs[('retune', 'a')], a, 'retuned c_s')
    assert np.max(np.abs(runs[('retune', 'a')] - ref.acceleration)) > 1e-2 * np.max(np.abs(ref.acceleration))


def test_a_variant_with_friction_clutches_takes_their_inputs_as_fmi_inputs_and_runs_as_simulate(runs, fmus):
    from fmpy import read_model_description
    md = read_model_description(str(fmus['clutches']))
    assert {v.name for v in md.modelVariables if v.causality == 'input'} == {'M_e', 'throttle', *CLUTCH_INPUTS}
    _no_error(runs, 'clutches')
    ref, _ = _clutch_reference()
    # the engine's steps, one communication step each, with the inputs held: simulate's to the bit
    assert np.array_equal(runs[('clutches', 'engine_speed')], ref.states[:, 4])   # J1
    assert np.array_equal(runs[('clutches', 'wheel_speed')], ref.states[:, 7])    # J4
    assert np.array_equal(runs[('clutches', 'wheel_angle')], ref.states[:, 3])
    assert np.ptp(ref.states[:, 7]) > 0.1 and len(ref.engine.events) > 2   # a run with mode changes


def test_the_series_truck_with_its_clutch_takes_the_clutch_input_and_runs_as_simulate(runs, fmus):
    from fmpy import read_model_description
    md = read_model_description(str(fmus['series_clutch']))
    by_name = {v.name: v for v in md.modelVariables}
    # the truck on its road: the road grade an input too (the hybrid engine runs it)
    assert {v.name for v in md.modelVariables if v.causality == 'input'} == {'M_e', 'throttle', 'clutch', 'grade'}
    assert {'clutch_slip', 'clutch_torque', 'clutch_mode'} <= {u.variable.name for u in md.outputs}
    assert 'gear' not in by_name and 'gear_engaged' not in by_name   # no gearbox: no gear input nor outputs
    assert float(by_name['clutch_torque_nm'].start) == SERIES_CLUTCH['clutch_torque_nm']
    _no_error(runs, 'series_clutch')
    ref, _ = _series_clutch_reference()
    model = DrivetrainModel(Params(**SERIES_CLUTCH), 'series')
    for out, joint in (('engine_speed', model.flywheel), ('wheel_speed', model.wheel)):
        assert np.array_equal(runs[('series_clutch', out)], ref.states[:, model.n + joint]), out
    assert len(ref.engine.events) >= 2   # the clutch slipped and locked again


def test_the_amt12_truck_launches_and_shifts_through_the_fmu_as_simulate(runs, fmus):
    # The FMU of config/amt12.yaml: the clutch a Real input, the gear an Integer one, the tables arrays
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu
    assert validate_fmu(str(fmus['amt12'])) == []
    md = read_model_description(str(fmus['amt12']), validate=True)
    by_name = {v.name: v for v in md.modelVariables}
    assert {v.name for v in md.modelVariables if v.causality == 'input'} == {'M_e', 'throttle', 'clutch', 'gear',
                                                                            'grade'}
    assert (by_name['gear'].type, by_name['gear'].min, by_name['gear'].max) == ('Integer', '0', '12')
    assert (by_name['clutch'].type, by_name['clutch'].min, by_name['clutch'].max) == ('Real', '0', '1')
    p = load_params(AMT12)
    for table in ('gearbox_i1', 'gearbox_i2', 'gearbox_i3'):
        assert [float(by_name[f'{table}[{g}]'].start) for g in range(1, 13)] == list(getattr(p, table))
        assert by_name[f'{table}[1]'].variability == 'fixed'
    assert f'{table}[13]' not in by_name and by_name['gearbox_gears'].start == '12'
    assert by_name['gear_start'].start == '1' and float(by_name['clutch_torque_nm'].start) == p.clutch_torque_nm
    outputs = {u.variable.name: u.variable for u in md.outputs}
    assert {*AMT12_OUT, *AMT12_INT_OUT} <= set(outputs) and outputs['clutch_torque'].unit == 'N.m'
    assert all(outputs[n].type == 'Integer' for n in AMT12_INT_OUT)

    _no_error(runs, 'amt12')
    ref, u = _amt12_reference(fmus['folder'])
    model, eng = ref.model, ref.engine
    # the states, through the launch's slip and lock and the shift: simulate's to the bit
    for out, joint in (('engine_speed', model.flywheel), ('wheel_speed', model.wheel)):
        assert np.array_equal(runs[('amt12', out)], ref.states[:, model.n + joint]), out
    assert np.array_equal(runs[('amt12', 'wheel_angle')], ref.states[:, model.wheel])
    # a too, at the start and through the gearbox's changes between steps (whose modes the FMU makes first)
    assert np.array_equal(runs[('amt12', 'a')], ref.acceleration)
    disc = model.joints.index('clutch_disc')
    slip = ref.states[:, model.n + model.flywheel] - ref.states[:, model.n + disc]
    np.testing.assert_allclose(runs[('amt12', 'clutch_slip')], slip, rtol=0, atol=1e-12 * np.max(np.abs(slip)))
    # the story: the clutch free, slipping, stuck; gear 1, 0 while changing, 2
    mode, gear = runs[('amt12', 'clutch_mode')], runs[('amt12', 'gear_engaged')]
    assert [int(m) for m in mode[np.r_[0, np.flatnonzero(np.diff(mode)) + 1]]][:3] == [2, -1, 0]
    assert [int(g) for g in gear[np.r_[0, np.flatnonzero(np.diff(gear)) + 1]]] == [1, 0, 2]
    # simulate's record k holds the inputs at t_k (a gear asked for then is already in it); the FMU's
    # outputs at t_k are the state the step to t_k left, before the inputs at t_k act
    req = runs[('amt12', 'gear_requested')]
    assert np.array_equal(req[1:], ref.gear_requested[:-1]) and req[0] == 1
    asked = np.r_[False, np.diff(ref.gear_requested) != 0]
    assert asked.sum() == 1
    assert np.array_equal(gear[~asked], ref.gear[~asked]) and np.array_equal(gear[asked], ref.gear[:-1][asked[1:]])
    # the clutch's mode and torque as the record of the next step has them, the inputs held: they differ
    # only where an input changes in that step (a mode change it commands), or where the holding torque
    # follows the engine torque the next step is given (a stuck clutch carries at most that change)
    ref_mode, ref_tq = ref.clutch_modes[:, 0], ref.clutch_torque[:, 0]
    dm = np.abs(np.diff(ref.torque, prepend=ref.torque[0]))
    same = mode == ref_mode
    assert np.count_nonzero(~same) <= len([e for e in eng.events if e.element == 'clutch_friction'])
    tq = runs[('amt12', 'clutch_torque')]
    err = np.abs(tq - ref_tq)[same]
    assert np.all(err <= dm[same] + 1e-9 * p.clutch_torque_nm), np.max(err - dm[same])
    held = same & (dm == 0)
    assert held.sum() > 3000 and np.array_equal(tq[held], ref_tq[held])


def test_the_brake_and_the_road_grade_are_inputs_and_run_as_simulate(runs, fmus):
    from fmpy import read_model_description
    md = read_model_description(str(fmus['braked']))
    assert {v.name for v in md.modelVariables if v.causality == 'input'} == {'M_e', 'throttle', 'clutch', 'brake',
                                                                            'gear', 'grade'}
    assert {'brake_slip', 'brake_torque', 'brake_mode'} <= {u.variable.name for u in md.outputs}
    _no_error(runs, 'hill_brake')
    ref, u = _hill_brake_reference(fmus['folder'])
    model = ref.model
    for out, joint in (('engine_speed', model.flywheel), ('wheel_speed', model.wheel)):
        assert np.array_equal(runs[('hill_brake', out)], ref.states[:, model.n + joint]), out
    # the hill slows the truck before the brake acts, the brake (sliding) then more
    v = ref.states[:, model.n + model.wheel]
    assert v[1500] < v[500] and (v[2999] - v[1500]) < (v[1500] - v[500])
    ib = ref.engine.elements.index('brake') - ref.engine.D
    mode = runs[('hill_brake', 'brake_mode')]
    assert mode[900] == 2 and np.all(mode[1100:] != 2) and np.all(runs[('hill_brake', 'gear_engaged')] == 1)
    # the torque as the next step's record has it where the brake input holds over that step (the brake
    # has no actuator lag: the record takes the input at t, the FMU's output the one before)
    tq = runs[('hill_brake', 'brake_torque')]
    brake = u[0, :len(tq)]
    held = (mode == ref.clutch_modes[:, ib]) & (np.diff(brake, prepend=brake[0]) == 0)
    assert held.sum() > 2000 and np.ptp(ref.clutch_torque[held, ib]) > 0.4 * BRAKE_NM
    np.testing.assert_allclose(tq[held], ref.clutch_torque[held, ib], rtol=0, atol=1e-9 * BRAKE_NM)


@pytest.mark.parametrize('job, expected', [
    ('bad_model', "parameter model = 'bogus'; expected one of paper, series"),
    ('clutch_on_later', "model = 'series' reads the inputs (clutch), but the FMU was built with (none)"),
    ('clutches_rk4', "integrator = 'rk4' with switching elements (friction clutch 'clutch1'"),
    ('bad_step', 'communication step = 0.0015 s is not a whole number of internal steps of 0.001 s'),
    ('unstable', "integrator 'rk4' with step 0.002 s is unstable for the 'series' model"),
    ('bad_param', "parameter 'c_s' = -1.0; a stiffness must be > 0"),
    ('bad_gear', 'input gear = 13 at t = 0.05 s is out of range; expected 0 (neutral) ... 12 (the gearbox has 12 '
                 'forward gears); refused, not clamped'),
    ('nan_clutch', 'input clutch = nan at t = 0.03 s; expected a finite number'),
    ('bad_count', 'parameter gearbox_gears = 13; expected 1 ... 12'),
    ('bad_ratio', 'gearbox_i2 = [2.7, 2.7, -1.0, 1.63'),
    ('gear_start', 'parameter gear_start = 13 (the start gear) is out of range; expected 0 (neutral) ... 12'),
])
def test_bad_input_is_refused_with_a_message(runs, job, expected):
    assert (job, 'error') in runs, f'{job} was not refused'
    assert 'failed with status' in runs[(job, 'error')]
    assert expected in runs[(job, 'log')], runs[(job, 'log')]


def test_one_process_runs_many_instances_refused_ones_among_them(fmus, tmp_path):
    # pythonfmu 0.7.0's binary over-releases the FMU script's namespace at every
    # instantiation; truck_drivetrain.fmu.hold_namespace balances it. With hold_namespace
    # emptied, this test failed 3 of 3 runs (the child crashed).
    paper, series = str(fmus['paper']), str(fmus['series'])
    short = {'stop': 1.0, 'interval': 0.01}
    jobs = ([{'name': f'p{k}', 'fmu': paper, **short} for k in range(3)]
            + [{'name': 'm', 'fmu': paper, **short, 'start_values': {'model': 'bogus'}},
               {'name': 's', 'fmu': paper, 'stop': 0.1, 'interval': 0.0015},
               {'name': 'u', 'fmu': series, **short, 'start_values': {'integrator': 'rk4', 'step': 0.002}},
               {'name': 'c', 'fmu': paper, **short, 'start_values': {'c_s': -1.0}}]
            + [{'name': f'q{k}', 'fmu': series, **short} for k in range(2)]
            + [{'name': 'last', 'fmu': paper, **short}])
    (tmp_path / 'runner.py').write_text(RUNNER)
    (tmp_path / 'jobs.json').write_text(json.dumps(jobs))
    proc = subprocess.run([sys.executable, str(tmp_path / 'runner.py'), str(tmp_path / 'jobs.json'),
                           str(tmp_path / 'out.npz')], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f'{proc.returncode}: {proc.stderr[-2000:]}'
    with np.load(tmp_path / 'out.npz') as z:
        errors = sorted(k.split(':')[0] for k in z.files if k.endswith(':error'))
        assert errors == ['c', 'm', 's', 'u']
        np.testing.assert_array_equal(z['last:wheel_angle'], z['p0:wheel_angle'])


@pytest.mark.parametrize('malloc', ['pymalloc', 'debug'])
def test_one_process_loads_runs_frees_and_reloads_the_fmu_50_times_and_exits_cleanly(fmus, tmp_path, malloc):
    # The three faults of pythonfmu 0.7.0's binary that truck_drivetrain.fmu balances (docs/fmu.md).
    # Each one undone in a scratch copy of the package failed this child: without hold_namespace
    # the namespace was freed at the first instantiation and the child crashed; without the
    # references a raising call keeps, at a free after a refusal; without _release_binaries the
    # pyState of every copy still loaded at exit was set (COPIES 6 LIVE 6), and exit() wrote into
    # freed heap, which aborts now and then ("corrupted double-linked list"), not every time.
    (tmp_path / 'cycles.py').write_text(CYCLES)
    env = {**os.environ, 'PYTHONMALLOC': malloc}
    proc = subprocess.run([sys.executable, str(tmp_path / 'cycles.py'), str(fmus['paper']), '50'],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, f'{proc.returncode}:\n{proc.stdout[-1000:]}\n{proc.stderr[-3000:]}'
    lines = proc.stdout.strip().splitlines()
    assert json.loads(lines[-2]) == {'refused': 15, 'simulated': 5, 'runs': 30, 'identical': True}
    copies, live = (int(w) for w in lines[-1].split()[1::2])
    assert copies >= 1 and live == 0, lines[-1]


def test_model_description_passes_fmpys_checks_and_declares_every_parameter(fmus):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmus['paper'])) == []
    md = read_model_description(str(fmus['paper']), validate=True)
    assert md.fmiVersion == '2.0' and md.coSimulation is not None and md.modelExchange is None
    by_name = {v.name: v for v in md.modelVariables}
    scalar = [s for s in PARAM_SPECS if isinstance(s.default, (bool, int, float))]  # FMI 2.0 has no lists
    assert len(scalar) >= 50
    # the plant's that name the FMU in the spec table too, with their kind's inclusive bounds (the start gear
    # as gear_start; the gearbox tables are arrays of the tables' length, none here: the amt12 test has them)
    carried = {fmi_name(s.name) for s in runner_specs('fmu') if s.type != 'double_array'}
    assert {'backlash', 'engine_lag', 'engine_delay', 'gear_start'} <= carried <= set(by_name)
    assert not any(n.startswith('gearbox_i') for n in by_name) and 'gearbox_gears' not in by_name
    assert float(by_name['backlash'].min) == 0.0 and by_name['eta_u'].max == '1' and by_name['c_s'].min is None
    for spec in scalar:
        v = by_name[spec.name]
        assert (v.causality, v.variability) == ('parameter', 'tunable'), spec.name
        assert spec.description in v.description
        if v.type == 'Real':
            assert v.unit == fmi_unit(spec.unit)[0], spec.name
            assert float(v.start) == getattr(Params(), spec.name)
    assert by_name['c_d'].start in ('INF', 'inf')
    for name in ('model', 'integrator', 'step', 'use_throttle'):
        assert (by_name[name].causality, by_name[name].variability) == ('parameter', 'fixed')
    assert {v.name for v in md.modelVariables if v.causality == 'input'} == {'M_e', 'throttle'}
    outputs = {u.variable.name: u.variable for u in md.outputs}
    assert {'a', 'wheel_angle', 'wheel_speed', 'engine_speed'} <= set(outputs)
    assert (outputs['a'].unit, outputs['wheel_speed'].unit) == ('m/s2', 'rad/s')
    # no direct feedthrough: a depends on the state only (Simulink sees no algebraic loop)
    assert all(u.dependencies == [] for u in md.outputs)
    assert md.defaultExperiment.stepSize == '0.01'


def test_the_config_and_variant_become_the_start_values(tmp_path):
    yaml_path = tmp_path / 'truck.yaml'
    yaml_path.write_text('/**:\n  ros__parameters:\n' + ''.join(
        f'    {s.name}: {".inf" if s.name == "c_d" else (2.0 * s.default if s.name == "m" else s.default)}\n'
        for s in PARAM_SPECS))
    assert main(['fmu', '--config', str(yaml_path), '--model', 'series', '--step', '0.0005',
                 '--out', str(tmp_path / 'T.fmu')]) == 0
    with zipfile.ZipFile(tmp_path / 'T.fmu') as z:
        root = ET.fromstring(z.read('modelDescription.xml'))
        assert any(n.startswith('binaries/linux64/') for n in z.namelist())
    start = {sv.get('name'): sv[0].get('start') for sv in root.iter('ScalarVariable')}
    assert float(start['m']) == 2.0 * Params().m
    assert (start['model'], float(start['step'])) == ('series', 0.0005)


def test_cli_builds_the_amt12_fmu_and_names_its_inputs_and_outputs(tmp_path, capsys):
    assert main(['fmu', '--config', AMT12, '--model', 'series', '--out', str(tmp_path / 'A.fmu')]) == 0
    line = capsys.readouterr().out.splitlines()[0]
    assert 'inputs M_e, throttle, clutch, grade, gear;' in line
    assert line.endswith('clutch_slip, clutch_torque, clutch_mode, gear_engaged, gear_requested)')


@pytest.mark.parametrize('argv, message', [
    (['--step', '0'], '--step = 0; expected a positive number'),
    (['--integrator', 'rk4', '--step', '0.01'], "integrator 'rk4' with step 0.01 s is unstable"),
    (['--model', 'paper', '--initial-speed', '1'], "the 'paper' model is tied to ground"),
])
def test_cli_refuses_bad_settings_before_writing(tmp_path, capsys, argv, message):
    out = tmp_path / 'T.fmu'
    assert main(['fmu', *argv, '--out', str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_a_parameter_the_fmu_does_not_carry_is_refused_at_build(tmp_path):
    from truck_drivetrain.fmu import FmuError
    with pytest.raises(FmuError, match=r'^the FMU does not carry sensors = True \(not a parameter of its own'):
        build_fmu(tmp_path / 'T.fmu', params=Params(sensors=True), variant='series')
    assert not (tmp_path / 'T.fmu').exists()


def test_cli_refuses_a_name_without_fmu_suffix(tmp_path, capsys):
    assert main(['fmu', '--out', str(tmp_path / 'T.zip')]) == 2
    assert "expected a name ending in .fmu" in capsys.readouterr().err
