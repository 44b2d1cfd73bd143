"""test/conftest.py itself: a domain per module, leased; a process left behind fails its test.

The checks run a small suite with this conftest in a child pytest, so that
what they provoke (a leaked process, a held domain) happens in there.
"""
import fcntl
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import conftest

HERE = Path(__file__).resolve().parent


def _suite(tmp_path, files: dict, env=None, config=os.devnull) -> subprocess.CompletedProcess:
    shutil.copy(HERE / 'conftest.py', tmp_path / 'conftest.py')
    for name, text in files.items():
        (tmp_path / name).write_text(textwrap.dedent(text))
    return subprocess.run([sys.executable, '-m', 'pytest', '-q', '-rA', '-p', 'no:cacheprovider', '-c',
                           str(config), '--rootdir', str(tmp_path), str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120,
                          env={k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None})


def test_the_valid_domains_are_fast_dds_ports_below_65536_outside_the_ephemeral_range():
    assert conftest.MAX_DOMAIN == 232
    assert conftest.PB + conftest.DG * 232 + 11 + conftest.PG * 62 == 65535
    lo, hi = conftest._ephemeral_ports()
    domains = conftest.usable_domains()
    assert 0 not in domains and len(domains) > 50
    for d in domains:
        first, last = conftest.PB + conftest.DG * d, conftest.PB + conftest.DG * d + 249
        assert last < lo or first > hi, d
    if (lo, hi) == (32768, 60999):
        assert domains == [*range(1, 101), *range(215, 233)]


def test_this_module_runs_on_its_own_leased_domain(ros_domain_id):
    assert os.environ['ROS_DOMAIN_ID'] == str(ros_domain_id)
    with open(conftest.LOCK_DIR / f'{ros_domain_id}.lock') as f:   # held: nobody else gets it
        with pytest.raises(BlockingIOError):
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    assert conftest.DomainLease.take(ros_domain_id) is None


def test_two_modules_get_two_domains_and_the_environment_is_restored(tmp_path):
    check = '''
        import os
        def test_domain(ros_domain_id):
            assert os.environ['ROS_DOMAIN_ID'] == str(ros_domain_id)
            print('DOMAIN', __name__, ros_domain_id)
    '''
    run = _suite(tmp_path, {'test_a.py': check, 'test_b.py': check,
                            'test_c.py': 'import os\ndef test_after():\n    print("AFTER", '
                                         'os.environ.get("ROS_DOMAIN_ID"))\n'},
                 env={'ROS_DOMAIN_ID': '77', 'TRUCK_TEST_DOMAIN': None})
    out = run.stdout + run.stderr
    assert run.returncode == 0, out
    domains = {line.split()[1]: int(line.split()[2]) for line in out.splitlines() if line.startswith('DOMAIN')}
    assert set(domains) == {'test_a', 'test_b'} and len(set(domains.values())) == 2, out
    assert set(domains.values()) <= set(conftest.usable_domains())


def test_the_override_puts_every_module_on_one_domain_and_a_bad_one_is_a_usage_error(tmp_path):
    check = 'def test_domain(ros_domain_id):\n    print("DOMAIN", ros_domain_id)\n'
    lease = conftest.DomainLease.any()   # a domain nobody uses, released for the child to take
    lease.release()
    run = _suite(tmp_path, {'test_a.py': check, 'test_b.py': check},
                 env={'TRUCK_TEST_DOMAIN': str(lease.domain)})
    assert run.returncode == 0, run.stdout + run.stderr
    assert [line for line in run.stdout.splitlines() if line.startswith('DOMAIN')] == \
        [f'DOMAIN {lease.domain}'] * 2
    for bad in ('233', '-1', 'seven'):
        run = _suite(tmp_path, {'test_a.py': check}, env={'TRUCK_TEST_DOMAIN': bad})
        assert run.returncode == pytest.ExitCode.USAGE_ERROR, run.stdout + run.stderr
        assert f"TRUCK_TEST_DOMAIN='{bad}': expected a ROS domain id, an integer in 0..232" in run.stderr


def test_a_process_left_behind_fails_its_test_and_is_killed(tmp_path):
    run = _suite(tmp_path, {'test_leak.py': '''
        import subprocess, sys
        import pytest

        @pytest.fixture(scope='module')
        def server():
            p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)  # server'])
            yield p
            p.kill()
            p.wait()

        def test_leaks():
            subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)  # leaked'])

        def test_leaks_a_grandchild_whose_parent_is_gone():
            code = "import subprocess, sys; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)  # orphan'])"
            subprocess.run([sys.executable, '-c', code], check=True)

        def test_waits_for_its_child():
            subprocess.run([sys.executable, '-c', 'pass'], check=True)

        def test_ends_its_child_just_after(tmp_path):
            p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(1)  # ending'])

        def test_starts_the_resource_tracker():   # lives as long as pytest, by design
            from multiprocessing import resource_tracker
            resource_tracker.ensure_running()

        def test_uses_the_module_server(server):
            assert server.poll() is None

        def test_uses_it_again(server):
            assert server.poll() is None
    '''})
    out = run.stdout + run.stderr
    assert run.returncode == 1, out
    errors = sorted(line.split()[1] for line in out.splitlines() if line.startswith('ERROR '))
    assert errors == ['test_leak.py::test_leaks', 'test_leak.py::test_leaks_a_grandchild_whose_parent_is_gone'], out
    # one teardown error each, saying why (pytest's short summary repeats it in full where CI is set)
    assert out.count('ERROR at teardown of') == 2, out
    for name in ('test_leaks', 'test_leaks_a_grandchild_whose_parent_is_gone'):
        section = out.split(f'ERROR at teardown of {name} ', 1)[1]
        assert section.split('\n', 1)[1].startswith(
            'this test left 1 process(es) running 5 s after it ended (killed now)'), out
    assert '# leaked' in out and '# orphan' in out and '# server' not in out and '# ending' not in out
    assert '7 passed, 2 errors' in out, out   # the test passed, its teardown failed
    assert not [p for p in conftest.psutil.process_iter(['cmdline'])
                if any('# leaked' in a or '# orphan' in a for a in p.info['cmdline'] or ())]


def test_a_module_fixture_that_leaves_its_process_fails_at_the_module_end(tmp_path):
    run = _suite(tmp_path, {'test_fixture_leak.py': '''
        import subprocess, sys
        import pytest

        @pytest.fixture(scope='module')
        def server():
            yield subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)  # kept'])

        def test_one(server):
            pass

        def test_two(server):
            pass
    '''})
    out = run.stdout + run.stderr
    assert run.returncode == 1, out
    assert 'this module (its module-scoped fixtures) left 1 process(es)' in out and '# kept' in out, out
    assert '2 passed, 1 error' in out, out


def test_a_hang_fails_its_test_with_a_traceback_and_the_run_goes_on(tmp_path):
    (tmp_path / 'setup.cfg').write_text('[tool:pytest]\ntimeout = 300\ntimeout_method = signal\n')
    run = _suite(tmp_path, {'test_hang.py': '''
        import threading
        import pytest

        @pytest.mark.timeout(2)
        def test_hangs():
            threading.Event().wait()   # hung_here

        def test_next():
            pass
    '''}, config='setup.cfg')
    out = run.stdout + run.stderr
    assert run.returncode == 1, out
    assert 'Failed: Timeout (>2.0s) from pytest-timeout' in out and 'hung_here' in out, out
    assert '1 failed, 1 passed' in out, out


def test_a_hang_in_a_c_wait_ends_the_run_with_every_stack_and_no_process_left(tmp_path):
    # An rclpy executor waiting in the main thread holds no Python frame the signal could run in.
    (tmp_path / 'setup.cfg').write_text('[tool:pytest]\ntimeout = 300\ntimeout_method = signal\n')
    run = _suite(tmp_path, {'test_stuck.py': '''
        import subprocess, sys
        import pytest
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        import conftest
        conftest.BACKSTOP_S = 2.0

        @pytest.mark.timeout(2)
        def test_stuck_in_rcl_wait():
            subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)  # stuck_child'])
            ctx = Context()
            rclpy.init(context=ctx)
            ex = SingleThreadedExecutor(context=ctx)
            ex.add_node(Node('stuck', context=ctx))
            ex.spin_once()   # no timeout: nothing ever comes

        def test_never_runs():
            pass
    '''}, config='setup.cfg')
    out = run.stdout + run.stderr
    assert run.returncode == 1, out
    assert 'test_stuck.py::test_stuck_in_rcl_wait still running 4 s in (limit 2 s)' in out, out
    assert 'Killed 1 child process(es); ending the run' in out and 'spin_once' in out, out
    assert 'passed' not in out
    assert not [p for p in conftest.psutil.process_iter(['cmdline'])
                if any('# stuck_child' in a for a in p.info['cmdline'] or ())]
