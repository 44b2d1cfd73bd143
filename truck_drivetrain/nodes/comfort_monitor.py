"""The ROS 2 node ``comfort_monitor`` (executable ``comfort_monitor``): live ISO 2631-1 metrics.

Subscribes ``vehicle/acceleration`` (geometry_msgs/AccelStamped, linear.x in
m/s²), weights it with Wd and publishes the running metrics on ``comfort``
as a diagnostic_msgs/DiagnosticArray, about once a second (``period``),
and once more on SIGINT or SIGTERM with every sample received so far (a
run shorter than a period still gets its metrics).
DiagnosticArray because every ROS 2 tool shows it (``ros2 topic echo``,
rqt_runtime_monitor, Foxglove, PlotJuggler) and its key/value list carries
named numbers with no custom message to build.

One DiagnosticStatus, name ``comfort: ISO 2631-1 Wd (x, seated)``, level OK,
message the ISO 2631-1 Annex C reaction for the a_w so far, values (SI,
strings as KeyValue requires):

========================  ====================================================
``a_w``                   weighted r.m.s. since the start (or ``~/reset``), m/s²
``running_rms``           weighted r.m.s. over the last ``tau`` s, m/s²
``mtvv``                  largest running r.m.s. so far, m/s²
``vdv``                   vibration dose value so far, m/s^1.75
``crest_factor``          peak / a_w of the weighted acceleration, -
``peak_jerk``             largest |da/dt| of the unweighted acceleration, m/s³
``rms_jerk``              r.m.s. jerk, m/s³
``duration_s``            time the metrics cover, s
``sample_rate_hz``        the rate the weighting runs at, Hz
``samples``               samples weighted
``gaps_filled``           samples missing from the stream and interpolated
``restarts``              times the stream went back in time (a new record)
========================  ====================================================

Per shift and per launch (:func:`truck_drivetrain.comfort.shift_metrics`),
once ``drivetrain/gearbox`` is published (a plant with a gearbox; with
``shifts`` true, the default): a second DiagnosticStatus, name
``comfort: shifts``, message ``N shifts, M launches``, values ``shifts``,
``launches``, ``samples`` (the samples the table covers), ``peak_jerk_max`` (m/s³, over the events), ``shift_time_mean_s``,
``clutch_energy_total_j`` and, for each event i (0, 1, … in time order),
``event_<i>_<key>`` for every key of ``comfort.SHIFT_KEYS`` (NaN where a
metric does not apply). The arrays are the samples whose stamps
``vehicle/acceleration``, ``drivetrain/gearbox`` and
``drivetrain/joint_states`` (``flywheel``, ``wheel`` velocities) share;
``drivetrain/clutch`` (slip; its torque is the one whose interruption is
measured) and ``drivetrain/backlash`` (the clunk) are used where they
cover the same stamps (``engine/torque_applied`` carries no stamp to
align). They are kept from the start (or the last ``~/reset``, or stamps
going back) and the table is recomputed over them at each report, so its
cost grows with the run: it is meant for drives of minutes.

The header stamp is that of the latest acceleration sample. The sample rate
is found from the stamps of the first messages (or set ``sample_rate``);
missing samples (a dropped message) are filled by linear interpolation so
the IIR weighting keeps its rate; stamps that go back start a new record.
Samples are weighted in blocks (``process_period``), not one by one, which
keeps the cost to a fraction of a percent of a core at 1 kHz
(bench/bench_comfort.py). ``~/reset`` (std_srvs/Trigger) restarts the metrics.
"""
from __future__ import annotations

import sys
import threading

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import AccelStamped
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile
from std_srvs.srv import Trigger

from sensor_msgs.msg import JointState

from ..comfort import MIN_RATE, SHIFT_KEYS, ComfortError, ComfortMeter, shift_metrics
from ._main import run_node
from ._node_params import NodeInputError, coerce_integers, declare, subscribe_when_published

__all__ = ['NODE_NAME', 'ComfortMonitorNode', 'main', 'annex_c_reaction']

NODE_NAME = 'comfort_monitor'
STATUS_NAME = 'comfort: ISO 2631-1 Wd (x, seated)'
SHIFT_STATUS_NAME = 'comfort: shifts'
_RATE_PROBE = 8    # messages whose stamps give the sample rate
_PRE_GEARBOX = 200  # samples per topic kept for the shift table before drivetrain/gearbox is heard


def annex_c_reaction(a_w: float) -> str:
    """ISO 2631-1:1997 Annex C's likely reaction to a weighted r.m.s. a_w (m/s²), public transport.

    The standard's bands overlap; this takes the lower edge of each.
    """
    for limit, text in ((0.315, 'not uncomfortable'), (0.5, 'a little uncomfortable'),
                        (0.8, 'fairly uncomfortable'), (1.25, 'uncomfortable'),
                        (2.0, 'very uncomfortable')):
        if a_w < limit:
            return text
    return 'extremely uncomfortable'


class ComfortMonitorNode(Node):
    """Weights vehicle/acceleration with Wd and publishes ``comfort`` (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.finished = threading.Event()
        self.exit_code = 0
        d = lambda *a, **k: declare(self, *a, **k)  # noqa: E731
        self.fixed_rate = d('sample_rate', 0.0, 'rate of vehicle/acceleration; 0: from its stamps',
                            'Hz', low=0.0, read_only=True)
        if self.fixed_rate and self.fixed_rate < MIN_RATE:
            raise NodeInputError(f"parameter 'sample_rate' = {self.fixed_rate:g} Hz; expected 0 (from "
                                 f'the stamps) or at least {MIN_RATE:g} Hz')
        self.tau = d('tau', 1.0, 'running r.m.s. integration time (MTVV)', 's', low=1e-3,
                     read_only=True)
        period = d('period', 1.0, 'publish period of comfort', 's', low=1e-3, read_only=True)
        process = d('process_period', 0.1, 'how often buffered samples are weighted', 's',
                    low=1e-3, read_only=True)
        self.shifts = d('shifts', True, 'report per-shift and per-launch metrics once drivetrain/gearbox '
                        'is published', read_only=True)
        self.add_pre_set_parameters_callback(lambda ps: coerce_integers(self, ps))
        # stamp (ns) -> values, per topic, for the shift table
        self._rec = {k: {} for k in ('acc', 'gear', 'speeds', 'clutch', 'backlash')}
        self._shift_rows: list[dict] = []
        if self.shifts:
            self._shift_subs = [
                subscribe_when_published(self, JointState, 'drivetrain/gearbox', self._on_gearbox, 1000)]
            # The shift table's other inputs only once a gearbox is published: on a plant without
            # one, a 100 Hz joint-state stream more made the monitor fall behind the acceleration
            # stream under load (samples lost from the comfort metrics).
            self._partners_timer = self.create_timer(0.05, self._subscribe_partners)
        # A deep queue: samples are taken in blocks, none should be lost between them.
        self._sub = subscribe_when_published(self, AccelStamped, 'vehicle/acceleration',
                                             self._on_accel, 1000)
        self.pub = self.create_publisher(DiagnosticArray, 'comfort', QoSProfile(depth=10))
        self.create_service(Trigger, '~/reset', self._srv_reset)
        self._buf_t: list[int] = []
        self._buf_a: list[float] = []
        self.meter: ComfortMeter | None = None
        self.fs = None
        self._last_ns = None          # stamp of the last sample fed to the meter
        self._last_a = None
        self.gaps_filled = 0
        self.restarts = 0
        self.samples = 0
        self.latest_stamp = None
        self.create_timer(process, self._process)
        self.create_timer(period, self._publish)
        self.get_logger().info(f'weighting {self._topic()} with Wd; {self.pub.topic_name} every '
                               f'{period:g} s')

    def _subscribe_partners(self):
        if not self.get_publishers_info_by_topic(self.resolve_topic_name('drivetrain/gearbox')):
            return
        self._partners_timer.cancel()
        self.destroy_timer(self._partners_timer)
        self._shift_subs += [
            subscribe_when_published(self, JointState, 'drivetrain/joint_states', self._on_states, 1000),
            subscribe_when_published(self, JointState, 'drivetrain/clutch', self._on_clutch, 1000),
            subscribe_when_published(self, JointState, 'drivetrain/backlash', self._on_backlash, 1000)]

    def _topic(self):
        return self.resolve_topic_name('vehicle/acceleration')

    def _on_accel(self, msg: AccelStamped):
        self._buf_t.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        self._buf_a.append(msg.accel.linear.x)
        if self.shifts:
            self._keep('acc', self._buf_t[-1], msg.accel.linear.x)

    # ------------------------------------------------------------------ the shift table's inputs
    @staticmethod
    def _stamp(msg) -> int:
        return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec

    @staticmethod
    def _joint(msg, name: str, field: str):
        try:
            return float(getattr(msg, field)[list(msg.name).index(name)])
        except (ValueError, IndexError):
            return None

    def _keep(self, topic: str, stamp: int, value) -> None:
        rec = self._rec[topic]
        rec[stamp] = value
        # Without a gearbox (yet) only the last second or so is kept: a plant without one
        # never grows this (a gearbox heard later still finds its first samples' partners).
        if not self._rec['gear'] and len(rec) > _PRE_GEARBOX:
            del rec[next(iter(rec))]

    def _on_gearbox(self, msg: JointState):
        gear, req = self._joint(msg, 'gear', 'position'), self._joint(msg, 'requested', 'position')
        if gear is not None:
            self._rec['gear'][self._stamp(msg)] = (gear, gear if req is None else req)

    def _on_states(self, msg: JointState):
        w_e, w_w = self._joint(msg, 'flywheel', 'velocity'), self._joint(msg, 'wheel', 'velocity')
        if w_e is not None and w_w is not None:
            self._keep('speeds', self._stamp(msg), (w_e, w_w))

    def _on_clutch(self, msg: JointState):
        slip, torque = self._joint(msg, 'clutch', 'velocity'), self._joint(msg, 'clutch', 'effort')
        if slip is not None and torque is not None:
            self._keep('clutch', self._stamp(msg), (slip, torque))

    def _on_backlash(self, msg: JointState):
        rate, open_ = self._joint(msg, 'half_shafts', 'velocity'), self._joint(msg, 'play_open', 'position')
        if rate is not None and open_ is not None:
            self._keep('backlash', self._stamp(msg), (open_, rate))

    def _shift_table(self) -> list[dict]:
        """shift_metrics over the samples every needed topic has (see the module docstring)."""
        rec = self._rec
        self._aligned = 0
        if not rec['gear']:
            return []
        stamps = sorted(set(rec['acc']) & set(rec['gear']) & set(rec['speeds']))
        self._aligned = len(stamps)
        if len(stamps) < 2:
            return []
        t = np.array(stamps, dtype=np.int64)
        gear = np.array([rec['gear'][s] for s in stamps])
        speeds = np.array([rec['speeds'][s] for s in stamps])
        kw = {}
        if all(s in rec['clutch'] for s in stamps):
            c = np.array([rec['clutch'][s] for s in stamps])
            kw.update(clutch_slip=c[:, 0], clutch_torque=c[:, 1])
        if all(s in rec['backlash'] for s in stamps):
            b = np.array([rec['backlash'][s] for s in stamps])
            kw.update(play_open=b[:, 0], play_speed=b[:, 1])
        try:
            return shift_metrics(t * 1e-9, gear[:, 0], speeds[:, 0], speeds[:, 1],
                                 np.array([rec['acc'][s] for s in stamps]), requested=gear[:, 1], **kw)
        except ComfortError as exc:
            self.get_logger().warning(f'no shift table: {exc}', throttle_duration_sec=10.0)
            return []

    def shift_status(self) -> DiagnosticStatus | None:
        """The ``comfort: shifts`` DiagnosticStatus, or None before drivetrain/gearbox is heard."""
        if not self.shifts or not self._rec['gear']:
            return None
        rows = self._shift_rows = self._shift_table()
        aligned = self._aligned
        n_shift = sum(r['kind'] != 'launch' for r in rows)
        n_launch = len(rows) - n_shift
        st = DiagnosticStatus(level=DiagnosticStatus.OK, name=SHIFT_STATUS_NAME, hardware_id='',
                              message=f'{n_shift} shifts, {n_launch} launches')
        done = [r for r in rows if r['complete']]
        jerk = [r['peak_jerk'] for r in done if np.isfinite(r['peak_jerk'])]
        times = [r['shift_time_s'] for r in done if r['kind'] != 'launch']
        energy = [r['clutch_energy_j'] for r in done if np.isfinite(r['clutch_energy_j'])]
        summary = dict(peak_jerk_max=max(jerk) if jerk else float('nan'),
                       shift_time_mean_s=float(np.mean(times)) if times else float('nan'),
                       clutch_energy_total_j=float(np.sum(energy)) if energy else float('nan'))
        st.values = [KeyValue(key='shifts', value=str(n_shift)), KeyValue(key='launches', value=str(n_launch)),
                     KeyValue(key='samples', value=str(aligned))]
        st.values += [KeyValue(key=k, value=f'{v:.9g}') for k, v in summary.items()]
        for i, r in enumerate(rows):
            for k in SHIFT_KEYS:
                v = r[k]
                text = f'{v:.9g}' if isinstance(v, float) else str(v)
                st.values.append(KeyValue(key=f'event_{i}_{k}', value=text))
        return st

    def _srv_reset(self, request, response):
        self._process()
        if self.meter is not None:
            self.meter.reset_metrics()
        for r in self._rec.values():
            r.clear()
        response.success = True
        response.message = 'comfort metrics restarted (the filter keeps its state)'
        return response

    def _start_meter(self, t_ns: np.ndarray) -> bool:
        if self.fixed_rate:
            fs = self.fixed_rate
        else:
            if len(t_ns) < _RATE_PROBE:
                return False
            dt = np.diff(t_ns[:_RATE_PROBE]).astype(float)
            dt = dt[dt > 0]
            if dt.size == 0:
                return False
            fs = 1e9 / float(np.median(dt))
        try:
            self.meter = ComfortMeter(fs, tau=self.tau)
        except ComfortError as exc:
            self.get_logger().error(f'{self._topic()}: {exc}; stopping')
            self.exit_code = 2
            self.finished.set()
            return False
        self.fs = fs
        self.get_logger().info(f'{self._topic()} at {fs:g} Hz')
        return True

    def _process(self):
        if not self._buf_t:
            return
        t_ns = np.array(self._buf_t, dtype=np.int64)
        a = np.array(self._buf_a, dtype=float)
        if self.meter is None and not self._start_meter(t_ns):
            return  # keep buffering until the rate is known
        self._buf_t, self._buf_a = [], []
        ok = np.isfinite(a)
        if not ok.all():
            self.get_logger().warning(f'{int((~ok).sum())} non-finite acceleration sample(s) skipped')
            t_ns, a = t_ns[ok], a[ok]
        if self._last_ns is not None and t_ns.size:
            back = np.flatnonzero(np.diff(np.concatenate([[self._last_ns], t_ns])) < 0)
            if back.size:
                k = int(back[0])
                self._feed(t_ns[:k], a[:k])
                self.restarts += 1
                self.get_logger().info('acceleration stamps went back: a new record, metrics restarted')
                self.meter.reset()
                for r in self._rec.values():
                    r.clear()
                self._last_ns = None
                t_ns, a = t_ns[k:], a[k:]
        self._feed(t_ns, a)

    def _feed(self, t_ns, a):
        if t_ns.size == 0:
            return
        period_ns = 1e9 / self.fs
        if self._last_ns is not None:
            keep = t_ns > self._last_ns           # a repeated stamp: the sample is already in
            t_ns, a = t_ns[keep], a[keep]
            if t_ns.size == 0:
                return
            t_all = np.concatenate([[self._last_ns], t_ns])
            a_all = np.concatenate([[self._last_a], a])
        else:
            t_all, a_all = t_ns, a
        # Samples on the uniform grid from the last one fed; missing ones interpolated.
        k = np.round((t_all - t_all[0]) / period_ns).astype(np.int64)
        first = 1 if self._last_ns is not None else 0
        grid = np.arange(first, k[-1] + 1)
        values = np.interp(grid, k, a_all)
        self.gaps_filled += int(len(grid) - (len(k) - first))
        self.meter.update(values)
        self.samples += len(values)
        self._last_ns = int(t_all[0] + round(k[-1] * period_ns))
        self._last_a = float(a_all[-1])
        self.latest_stamp = int(t_all[-1])

    def status(self) -> DiagnosticStatus:
        """The comfort DiagnosticStatus as it stands (see the module docstring)."""
        st = DiagnosticStatus(level=DiagnosticStatus.OK, name=STATUS_NAME, hardware_id='')
        if self.meter is None:
            st.message = 'waiting for vehicle/acceleration'
            return st
        m = self.meter.metrics()
        st.message = annex_c_reaction(m['a_w'])
        values = dict(a_w=m['a_w'], running_rms=self.meter.running_rms, mtvv=m['mtvv'], vdv=m['vdv'],
                      crest_factor=m['crest_factor'], peak_jerk=m['peak_jerk'],
                      rms_jerk=m['rms_jerk'], duration_s=m['duration_s'], sample_rate_hz=self.fs)
        st.values = [KeyValue(key=k, value=f'{v:.9g}') for k, v in values.items()]
        st.values += [KeyValue(key=k, value=str(v)) for k, v in
                      (('samples', self.samples), ('gaps_filled', self.gaps_filled),
                       ('restarts', self.restarts))]
        return st

    def close(self):
        """The last report, with every sample received, before the node goes (reliable readers get it)."""
        try:
            self._take_waiting()
            self._publish()
            self.pub.wait_for_all_acked(Duration(nanoseconds=500_000_000))
        except Exception:  # noqa: BLE001 - shutting down: nothing to report it to
            pass

    def _take_waiting(self) -> None:
        """Samples DDS holds that no callback has taken yet: a stop can come between the two."""
        from rclpy.serialization import deserialize_message

        from . import rclpy_adapter
        sub = self._sub.get('sub')
        if sub is None or not rclpy_adapter.internals_available()[0]:
            return
        while (taken := rclpy_adapter.take_raw(sub, AccelStamped)) is not None:
            self._on_accel(deserialize_message(taken[0], AccelStamped))

    def _publish(self):
        self._process()
        arr = DiagnosticArray()
        if self.latest_stamp is not None:
            arr.header.stamp.sec, arr.header.stamp.nanosec = divmod(self.latest_stamp, 1_000_000_000)
        else:
            arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [self.status()]
        shifts = self.shift_status()
        if shifts is not None:
            arr.status.append(shifts)
        self.pub.publish(arr)


def main(argv=None) -> int:
    """Run the node until stopped; 2 with one line on stderr for bad parameters."""
    # Our own signal handling: rclpy's would end the context before the last report is out.
    return run_node(ComfortMonitorNode, argv, NODE_NAME, on_signal=lambda node, signum: node.finished.set())


if __name__ == '__main__':
    sys.exit(main())
