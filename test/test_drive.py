"""`truck-drivetrain drive` over real DDS: the simulator (amt12, lockstep), driver, amt_controller, comfort_monitor.

A 40 s profile (a launch, then upshifts): two drives are the same to the bit
(every message the simulator recorded: its states, the clutch and gearbox
topics, the commands as received), the speed follows the profile within
1 km/h r.m.s. outside the shifts, and the shift table has the launch and the
upshifts. The drive command runs its processes as children; the module's
domain (conftest) reaches them through the environment.
"""
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(600)

#: 40 s: stand 2 s, up to 8 m/s (28.8 km/h) by 22 s, hold.
PROFILE = 'time_s,speed_mps\n0,0\n2,0\n22,8\n40,8\n'


def _drive(tmp_path: Path, name: str, *extra) -> tuple[Path, dict]:
    prof = tmp_path / 'profile.csv'
    if not prof.exists():
        prof.write_text(PROFILE)
    out = tmp_path / name
    r = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'drive', '--profile', str(prof), '--out', str(out),
                        *extra], capture_output=True, text=True, timeout=540)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, json.loads((out / 'report.json').read_text())


def _messages(bag: Path) -> dict:
    """Every message of the record by topic: [(log time ns, CDR bytes)] in the file's order."""
    from mcap.reader import make_reader
    out = {}
    with open(bag, 'rb') as fh:
        for _, channel, m in make_reader(fh).iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((m.log_time, bytes(m.data)))
    return out


@pytest.fixture(scope='module')
def two_drives(tmp_path_factory):
    base = tmp_path_factory.mktemp('drive')
    return _drive(base, 'a'), _drive(base, 'b')


def test_a_drive_twice_is_the_same_to_the_bit(two_drives):
    (a, _), (b, _) = two_drives
    ma, mb = _messages(a / 'drive.mcap'), _messages(b / 'drive.mcap')
    for topic in ('/drivetrain/joint_states', '/vehicle/acceleration', '/engine/torque_applied',
                  '/drivetrain/clutch', '/drivetrain/gearbox', '/engine/torque', '/clutch/command',
                  '/gearbox/command', '/brake/command', '/road/grade'):
        assert topic in ma, f'{topic} not recorded; the record has {sorted(ma)}'
    assert sorted(ma) == sorted(mb)
    for topic in ma:
        assert len(ma[topic]) == len(mb[topic]), topic
        diff = next((i for i, (x, y) in enumerate(zip(ma[topic], mb[topic])) if x != y), None)
        assert diff is None, f'{topic}: message {diff} differs between the two drives'
    # one state per tick over the 40 s, and one command of each paired input per tick
    n = len(ma['/drivetrain/joint_states'])
    assert n == 4000
    for topic in ('/engine/torque', '/clutch/command', '/gearbox/command', '/brake/command', '/road/grade'):
        assert len(ma[topic]) == n, topic


def test_the_drive_follows_the_profile_and_tabulates_its_shifts(two_drives):
    (a, rep), _ = two_drives
    assert rep['speed_rms_error_kmh'] < 1.0
    with open(a / 'shifts.csv') as fh:
        rows = list(csv.DictReader(fh))
    kinds = [(r['kind'], int(r['from_gear']), int(r['to_gear'])) for r in rows]
    assert kinds[0] == ('launch', 0, 1)
    ups = [k for k in kinds if k[0] == 'upshift']
    assert len(ups) >= 2 and ups[:2] == [('upshift', 1, 2), ('upshift', 2, 3)]
    for r in rows[:3]:
        assert r['complete'] == 'True' and float(r['shift_time_s']) > 0 and float(r['peak_jerk']) > 0
        assert math.isfinite(float(r['clutch_energy_j'])) and float(r['clutch_energy_j']) > 0
    assert rep['shifts'] == len(ups) and rep['launches'] == 1
    assert (a / 'shifts.png').stat().st_size > 0


def test_the_drive_command_refuses_bad_input_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, '-m', 'truck_drivetrain', 'drive', '--profile', str(tmp_path / 'none.csv'),
                        '--out', str(tmp_path / 'o')], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and 'none.csv' in r.stderr
