"""The ROS 2 node ``truck_drivetrain_analyser`` (executable ``analyser``): analyse a bag, report, exit.

It runs the same pipeline as ``truck-drivetrain analyse``
(:func:`truck_drivetrain.analysis.run_report`), writes report.json,
spectra.csv and Figs 7-12 to ``out_dir``, publishes a one-message summary as
a diagnostic_msgs/DiagnosticArray on ``analysis/summary`` (reliable,
transient-local, depth 1: a subscriber that joins late still gets it), keeps
it available for ``linger`` seconds and exits 0. Bad input (no such bag, a
missing topic, a record shorter than a segment, bad parameters) is logged in
one line, published as an ERROR status, and the exit code is 2.

Parameters: ``bag_path``, ``input``, ``output``, ``segment``, ``overlap``,
``window``, ``detrend``, ``paper_settings``, ``out_dir``, ``svg``, ``linger``.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ._main import run_node

__all__ = ['NODE_NAME', 'SUMMARY_TOPIC', 'SUMMARY_QOS', 'AnalyserNode', 'summary_status', 'main']

NODE_NAME = 'truck_drivetrain_analyser'
#: Relative, so a namespace or a remap moves it.
SUMMARY_TOPIC = 'analysis/summary'
SUMMARY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

_PARAMS = {
    # name: (default, type, description, range)
    'bag_path': ('', ParameterType.PARAMETER_STRING, 'the MCAP recording to analyse', None),
    'input': ('/engine/torque_applied', ParameterType.PARAMETER_STRING,
              'input signal x: TOPIC or TOPIC:FIELD', None),
    'output': ('/vehicle/acceleration', ParameterType.PARAMETER_STRING,
               'output signal y: TOPIC or TOPIC:FIELD', None),
    'segment': (1024, ParameterType.PARAMETER_INTEGER, 'samples per Welch segment',
                IntegerRange(from_value=8, to_value=1 << 30, step=1)),
    'overlap': (0.5, ParameterType.PARAMETER_DOUBLE, 'overlap fraction of consecutive segments, [0, 1)',
                FloatingPointRange(from_value=0.0, to_value=0.99, step=0.0)),
    'window': ('hann', ParameterType.PARAMETER_STRING, "scipy.signal window, e.g. hann or 'tukey,0.25'", None),
    'detrend': ('constant', ParameterType.PARAMETER_STRING, 'per-segment detrending: constant, linear, none',
                None),
    'paper_settings': (False, ParameterType.PARAMETER_BOOL,
                       "the paper's analysis: one 4096-point segment, no overlap", None),
    'out_dir': ('', ParameterType.PARAMETER_STRING,
                'where the report goes (default: <bag>_report next to the bag)', None),
    'svg': (False, ParameterType.PARAMETER_BOOL, 'also write the figures as SVG', None),
    'linger': (3.0, ParameterType.PARAMETER_DOUBLE,
               's to stay up after publishing the summary, for late subscribers',
               FloatingPointRange(from_value=0.0, to_value=3600.0, step=0.0)),
}


def _fmt_list(values) -> str:
    return ', '.join(f'{v:.4g}' for v in values)


def summary_status(report: dict, name: str = NODE_NAME) -> DiagnosticStatus:
    """The report as a DiagnosticStatus: peaks, coherence, random errors, files."""
    st = DiagnosticStatus()
    st.name = f'{name}: {Path(report.get("bag", "")).name}'
    st.hardware_id = str(report.get('bag', ''))
    warnings = report.get('warnings', [])
    st.level = DiagnosticStatus.WARN if (report.get('loss') or report.get('truncated')) else DiagnosticStatus.OK
    peaks = report['peaks_hz']
    top = {k: (v[0] if v else None) for k, v in peaks.items()}
    coh = report['coherence']

    def f4(v):
        return 'nan' if v is None else f'{v:.4g}'

    st.message = (f"output peak {f4(top['output_autospectrum'])} Hz, transfer-function peak "
                  f"{f4(top['transfer_function'])} Hz, coherence {f4(coh['mean_below_5_hz'])} below / "
                  f"{f4(coh['mean_above_5_hz'])} above 5 Hz")
    err = report['random_error']
    kv = {
        'bag': str(report.get('bag', '')),
        'input': f"{report['input']['topic']}:{report['input']['field']}",
        'output': f"{report['output']['topic']}:{report['output']['field']}",
        'sample_rate_hz': f"{report['sample_rate_hz']:g}",
        'n_samples': str(report['n_samples']),
        'segment': str(report['segment']),
        'averages': str(report['averages']),
        'bias_resolution_hz': f"{report['bias_resolution_hz']:.6g}",
        **{f'peaks_{k}_hz': _fmt_list(v) for k, v in peaks.items()},
        'coherence_mean_below_5_hz': f4(coh['mean_below_5_hz']),
        'coherence_mean_above_5_hz': f4(coh['mean_above_5_hz']),
        'random_error_autospectrum': f4(err['autospectrum']),
        'random_error_cross_spectrum_at_peak': f4(err['cross_spectrum_at_peak']),
        'random_error_coherence_at_peak': f4(err['coherence_at_peak']),
        'loss': report.get('loss', '') or '',
        'warnings': ' | '.join(warnings),
    }
    model = report.get('model')
    if model and model['agreement']['bins']:
        ag = model['agreement']
        kv['model_agreement'] = f"{ag['within']}/{ag['bins']} bins within {ag['k']:g} sigma ({model['variant']})"
    for name_, path in report.get('files', {}).items():
        kv[f'file_{name_}'] = path
    st.values = [KeyValue(key=k, value=v) for k, v in kv.items()]
    return st


class AnalyserNode(Node):
    """Declares the parameters, runs one analysis, publishes its summary."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        for name, (default, ptype, text, rng) in _PARAMS.items():
            desc = ParameterDescriptor(name=name, type=ptype, description=text, read_only=True)
            if isinstance(rng, FloatingPointRange):
                desc.floating_point_range = [rng]
            elif isinstance(rng, IntegerRange):
                desc.integer_range = [rng]
            self.declare_parameter(name, default, desc)
        self.pub = self.create_publisher(DiagnosticArray, SUMMARY_TOPIC, SUMMARY_QOS)
        self.report: dict | None = None

    def _p(self, name):
        return self.get_parameter(name).value

    def analyse(self) -> int:
        """Run the analysis and publish; 0 on success, 2 on bad input (logged and published)."""
        import argparse

        from ..analysis import AnalysisError, run_report
        from ..cli import BAD_INPUT
        from ..commands.analyse import _window

        bag = str(self._p('bag_path'))
        try:
            if not bag:
                raise AnalysisError('parameter bag_path is empty; expected the MCAP file to analyse')
            out_dir = self._p('out_dir') or str(Path(bag).with_suffix('')) + '_report'
            try:
                window = _window(str(self._p('window')))
            except argparse.ArgumentTypeError as exc:
                raise AnalysisError(str(exc)) from None
            self.report = run_report(
                bag, out_dir, self._p('input'), self._p('output'), int(self._p('segment')),
                float(self._p('overlap')), window,
                detrend=str(self._p('detrend')), paper_settings=bool(self._p('paper_settings')),
                formats=('png', 'svg') if self._p('svg') else ('png',))
        except BAD_INPUT as exc:
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            self.get_logger().error(f'analysis of {bag or "(no bag)"} failed: {msg}')
            st = DiagnosticStatus(level=DiagnosticStatus.ERROR, name=f'{NODE_NAME}: {Path(bag).name}',
                                  message=msg, hardware_id=bag)
            # the verdict stands before anyone can hear it: a SIGINT on receipt must not make it 1
            self.exit_code = 2
            self._publish(st)
            return 2
        for w in self.report.get('warnings', []):
            self.get_logger().warning(w)
        st = summary_status(self.report)
        self.exit_code = 0
        self._publish(st)
        self.get_logger().info(f'{st.message}; report in {self.report["files"]["report"]}')
        return 0

    def _publish(self, status: DiagnosticStatus):
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self.pub.publish(msg)


def main(argv=None) -> int:
    """Analyse, publish the summary, stay up ``linger`` s; 0, or 2 for bad input."""
    return run_node(AnalyserNode, argv, NODE_NAME, work=_analyse_and_linger)


def _analyse_and_linger(node, executor) -> int:
    node.exit_code = 1   # if stopped before the analysis answers
    node.exit_code = node.analyse()
    # Stay up so that the transient-local summary reaches subscribers that join late.
    deadline = time.monotonic() + float(node.get_parameter('linger').value)
    while rclpy.ok() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=min(0.1, max(0.0, deadline - time.monotonic())))
    return node.exit_code



if __name__ == '__main__':
    sys.exit(main())
