"""Test set-up: isolation of every test module, on this machine and from concurrent runs.

- DDS on localhost only, and each test module on a ROS_DOMAIN_ID of its own
  (``ros_domain_id``): leased under an OS lock, so two test runs on one machine
  never share a domain, and one that some other process already uses (its UDP
  ports are bound) is never taken. ``TRUCK_TEST_DOMAIN=N`` puts every module on N.
- A test that leaves a process of its own behind fails, naming it; the
  process is killed. A module's fixtures are checked the same way when the
  module ends.
- With pytest-timeout's signal method a hang fails its test with a traceback;
  a hang inside a C call (an rclpy wait in the main thread) cannot take the
  signal, so a backstop ends the run, with every thread's stack and without
  leaving a process behind.
"""
from __future__ import annotations

import ctypes
import errno
import faulthandler
import os
import random
import sys
import threading
from pathlib import Path

import psutil
import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('MPLBACKEND', 'Agg')

# ---------------------------------------------------------------------- domains
#: Fast DDS's (the RTPS default) port mapping: a participant of domain d uses
#: PB + DG*d + {0, 1} (multicast) and PB + DG*d + {10, 11} + PG*id (unicast).
PB, DG, PG = 7400, 250, 2
#: The highest domain whose ports all fit below 65536: 7400 + 250*232 + 11 + 2*62 = 65535.
MAX_DOMAIN = (65535 - PB - 11) // DG
LOCK_DIR = Path('/tmp/truck_drivetrain_test_domains')   # machine-wide, whatever TMPDIR says
ENV_OVERRIDE = 'TRUCK_TEST_DOMAIN'


def _ephemeral_ports() -> tuple[int, int]:
    """The kernel's range for automatically assigned ports (Linux default 32768..60999)."""
    try:
        lo, hi = Path('/proc/sys/net/ipv4/ip_local_port_range').read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


def usable_domains() -> list[int]:
    """Domains whose DDS ports cannot collide with an automatically assigned port.

    All 250 ports of a domain stay outside the kernel's range. Domain 0 is
    left out too: it is every ROS 2 process's default. On Linux's default
    range this is 1..100 and 215..232 (the ROS 2 docs' advice, less 101, whose
    last ports reach 32768).
    """
    lo, hi = _ephemeral_ports()
    return [d for d in range(1, MAX_DOMAIN + 1) if PB + DG * (d + 1) - 1 < lo or PB + DG * d > hi]


def _bound_udp_ports() -> set[int]:
    """Local UDP ports bound on this machine (in this network namespace)."""
    ports = set()
    for table in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            ports.add(int(line.split()[1].rsplit(':', 1)[1], 16))
    return ports


def _in_use(domain: int, ports: set[int]) -> bool:
    return any(PB + DG * domain <= p < PB + DG * (domain + 1) for p in ports)


class DomainLease:
    """An exclusive flock on LOCK_DIR/<domain>.lock, held until :meth:`release` (or our exit)."""

    def __init__(self, domain: int, fd: int):
        self.domain, self._fd = domain, fd

    @classmethod
    def take(cls, domain: int) -> 'DomainLease | None':
        """The lease of ``domain``, or None if another run holds it."""
        import fcntl
        try:
            LOCK_DIR.mkdir()
            LOCK_DIR.chmod(0o1777)   # every user's runs lease here (the umask would narrow mkdir's mode)
        except FileExistsError:
            pass
        path = LOCK_DIR / f'{domain}.lock'
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        except PermissionError:   # another user's file: a read-only descriptor locks as well
            fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                return None
            raise
        return cls(domain, fd)

    @classmethod
    def any(cls) -> 'DomainLease':
        """A free domain, tried in a random order: not leased by another run, no port of it bound."""
        candidates = usable_domains()
        random.SystemRandom().shuffle(candidates)
        ports = _bound_udp_ports()
        for d in candidates:
            if _in_use(d, ports):
                continue
            lease = cls.take(d)
            if lease is None:
                continue
            if _in_use(d, _bound_udp_ports()):   # someone without the lock started meanwhile
                lease.release()
                continue
            return lease
        raise RuntimeError(f'no free ROS domain: all of {candidates[0]}..{candidates[-1]} are leased '
                           f'(in {LOCK_DIR}) or have their DDS ports bound')

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)   # closing drops the flock
            self._fd = None


def _override() -> int | None:
    text = os.environ.get(ENV_OVERRIDE, '').strip()
    if not text:
        return None
    try:
        domain = int(text)
    except ValueError:
        domain = -1
    if not 0 <= domain <= MAX_DOMAIN:
        raise pytest.UsageError(f'{ENV_OVERRIDE}={text!r}: expected a ROS domain id, an integer in '
                                f'0..{MAX_DOMAIN} (Fast DDS: 7400 + 250*id + 11 + 2*participant < 65536)')
    return domain


def pytest_configure(config):
    _override()   # a bad TRUCK_TEST_DOMAIN is one usage error, before any test


_session_lease: list[DomainLease] = []   # with TRUCK_TEST_DOMAIN: one lease for the whole run


@pytest.fixture(scope='module', autouse=True)
def ros_domain_id() -> int:
    """This module's ROS_DOMAIN_ID, set in os.environ while it runs (child processes inherit it).

    An rclpy Context reads it when it is initialised: contexts are made inside
    the module (RosHarness, module fixtures), never at session scope.
    """
    domain = _override()
    if domain is None:
        lease = DomainLease.any()
    else:
        if not _session_lease:
            lease = DomainLease.take(domain)
            if lease is None:
                raise RuntimeError(f'{ENV_OVERRIDE}={domain}: another test run holds that domain '
                                   f'({LOCK_DIR / f"{domain}.lock"})')
            _session_lease.append(lease)
        lease = _session_lease[0]
    old = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = str(lease.domain)
    try:
        yield lease.domain
    finally:
        if old is None:
            os.environ.pop('ROS_DOMAIN_ID', None)
        else:
            os.environ['ROS_DOMAIN_ID'] = old
        if lease not in _session_lease:
            lease.release()


# ---------------------------------------------------------------------- processes left behind
def _long_lived_pids() -> set[int]:
    """Helpers of this very process that live as long as it by design, and end with it:
    multiprocessing's resource tracker (dask's spawned workers start it) and fork server.

    By pid, not by command line: the resource tracker of a killed node, re-parented to us,
    is a process left behind like any other.
    """
    pids = set()
    tracker = sys.modules.get('multiprocessing.resource_tracker')
    pids.add(getattr(getattr(tracker, '_resource_tracker', None), '_pid', None))
    server = sys.modules.get('multiprocessing.forkserver')
    pids.add(getattr(getattr(server, '_forkserver', None), '_forkserver_pid', None))
    return pids - {None}


#: Seconds a test's processes get to end by themselves before they are killed.
GRACE_S = 5.0
_ME = psutil.Process()


def _become_subreaper() -> None:
    # Orphans (children of a killed `hil`, say) are re-parented to this process instead of init, so
    # they stay visible as our descendants and are checked (PR_SET_CHILD_SUBREAPER, Linux only).
    if sys.platform.startswith('linux'):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(36, 1, 0, 0, 0)
        except (OSError, AttributeError):
            pass


_become_subreaper()


def _key(p: psutil.Process):
    try:
        return p.pid, p.create_time()
    except psutil.Error:
        return p.pid, None


def _descendants() -> list[psutil.Process]:
    return _ME.children(recursive=True)


def _running(p: psutil.Process) -> bool:
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def _kill(procs: list[psutil.Process]) -> None:
    for p in procs:
        try:
            p.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(procs, timeout=GRACE_S)


def _describe(p: psutil.Process) -> str:
    try:
        return f'pid {p.pid}: {" ".join(p.cmdline()) or p.name()}'
    except psutil.Error:
        return f'pid {p.pid}'


def _is_long_lived(p: psutil.Process) -> bool:
    return p.pid in _long_lived_pids()


def _owned_by(p: psutil.Process, owners: set) -> bool:
    """True if an ancestor of ``p`` below this process is one of ``owners`` (keys)."""
    try:
        for parent in p.parents():
            if parent.pid == _ME.pid:
                return False
            if _key(parent) in owners:
                return True
    except psutil.Error:
        pass
    return False


def _reap_leftovers(before: set, what: str) -> None:
    """Fail (naming them) if processes not in ``before`` are still there after a grace; kill them."""
    new = [p for p in _descendants() if _key(p) not in before and not _owned_by(p, before)
           and not _is_long_lived(p)]
    if not new:
        return
    # a process that is ending (or a zombie of ours, which this reaps) is not left behind
    _, alive = psutil.wait_procs(new, timeout=GRACE_S)
    alive = [p for p in alive if _running(p)]
    if not alive:
        return
    names = [_describe(p) for p in alive]
    _kill(alive)
    pytest.fail(f'{what} left {len(names)} process(es) running {GRACE_S:g} s after it ended '
                '(killed now):\n  ' + '\n  '.join(names), pytrace=False)


@pytest.fixture(scope='module', autouse=True)
def _module_leaves_no_process(ros_domain_id):
    # after the domain's set-up and before its release: nothing of the module outlives its lease
    before = {_key(p) for p in _descendants()}
    yield
    _reap_leftovers(before, 'this module (its module-scoped fixtures)')


@pytest.fixture(autouse=True)
def _test_leaves_no_process():
    # the processes of module fixtures (and what they start later) are older: checked at module end
    before = {_key(p) for p in _descendants()}
    yield
    _reap_leftovers(before, 'this test')


def pytest_sessionfinish(session):
    left = [p for p in _descendants() if not _is_long_lived(p) and _running(p)]
    if left:
        names = [_describe(p) for p in left]
        _kill(left)
        sys.stderr.write('\nconftest: processes left at the end of the run (killed):\n  '
                         + '\n  '.join(names) + '\n')
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


# ---------------------------------------------------------------------- the timeout's backstop
#: Seconds after a test's timeout at which a hang the signal could not break ends the run.
BACKSTOP_S = 60.0


def _backstop(item, timeout: float) -> None:
    left = _descendants()
    _kill(left)
    capman = item.config.pluginmanager.getplugin('capturemanager')
    if capman is not None:   # back to the real stderr (what the test wrote is lost with this process)
        capman.suspend_global_capture(in_=True)
    sys.stderr.write(f'\n+++ {item.nodeid} still running {timeout + BACKSTOP_S:g} s in (limit '
                     f'{timeout:g} s): the main thread is stuck where the signal cannot reach it '
                     f'(a C call). Killed {len(left)} child process(es); ending the run. Every thread:\n')
    sys.stderr.flush()
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    sys.stderr.flush()
    os._exit(1)


@pytest.hookimpl(optionalhook=True, tryfirst=True)
def pytest_timeout_set_timer(item, settings):
    if settings.method == 'signal':
        timer = threading.Timer(settings.timeout + BACKSTOP_S, _backstop, (item, settings.timeout))
        timer.daemon = True
        timer.name = f'timeout backstop {item.nodeid}'
        timer.start()
        item._timeout_backstop = timer
    # None: pytest-timeout's own implementation sets the signal as well


@pytest.hookimpl(optionalhook=True, tryfirst=True)
def pytest_timeout_cancel_timer(item):
    timer = getattr(item, '_timeout_backstop', None)
    if timer is not None:
        timer.cancel()


def pytest_sessionstart(session):
    """Compile the package's stepping loops into numba's on-disk cache before any test runs.

    A fresh clone has no cache: the first node a test starts would compile the hybrid engine's
    kernel itself (half a minute quiet, minutes on a loaded machine) inside its start-up wait.
    Here it happens once, outside every test's timeout; the nodes then load it from the cache.
    """
    import numpy as np
    from truck_drivetrain import DrivetrainModel, Params
    from truck_drivetrain.plant import Plant
    plant = Plant(DrivetrainModel(Params(backlash=0.01), 'series'), 1e-3)
    plant.reset(plant.equilibrium(150.0), 150.0)
    plant.run(np.full(10, 150.0), 10)
