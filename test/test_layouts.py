"""config/foxglove_layout.json and config/plotjuggler_layout.xml: they parse, and they plot what the package publishes.

The topics and fields are not checked against a list: the HIL set
(`truck-drivetrain hil`) runs over DDS, a test node subscribes to every
topic a layout names, and each plotted path is evaluated on the message
that really arrived, the way Foxglove (message path syntax) and PlotJuggler
(its ROS parser's series names) read them. A renamed topic or field then
fails here. The same paths are evaluated on the run's recording (replay).
"""
import importlib
import json
import math
import re
import signal
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import psutil
import pytest

from nodetools import PYTHON, RosHarness

SOURCE = Path(__file__).resolve().parents[1]
FOXGLOVE = SOURCE / 'config' / 'foxglove_layout.json'
PLOTJUGGLER = SOURCE / 'config' / 'plotjuggler_layout.xml'
#: Published by comfort_monitor, not recorded by the simulator (live only).
LIVE_ONLY = {'/comfort'}


# ---------------------------------------------------------------------- reading the layouts
def foxglove_paths(text: str | None = None) -> list[str]:
    """Every message path of every plot panel of the Foxglove layout."""
    layout = json.loads(FOXGLOVE.read_text() if text is None else text)
    return [p['value'] for cfg in layout['configById'].values() for p in cfg['paths']]


def plotjuggler_curves(text: str | None = None) -> list[str]:
    """Every curve (series name) of the PlotJuggler layout."""
    root = ET.fromstring(PLOTJUGGLER.read_text() if text is None else text)
    return [c.get('name') for c in root.iter('curve')]


def foxglove_topic(path: str) -> str:
    return path.split('.', 1)[0]


_STEP = re.compile(r'\.(?P<field>[A-Za-z_]\w*)|\[(?P<index>-?\d+)\]'
                   r'|\[:\]\{(?P<key>\w+)=="(?P<value>[^"]*)"\}')


def foxglove_value(path: str, messages: dict) -> float:
    """The number Foxglove plots for ``path`` on the latest message of its topic.

    The subset of Foxglove's message path syntax the layout uses: fields
    (``.accel.linear.x``), indices (``[-1]``) and a filter on a slice
    (``[:]{key=="a_w"}``); a string value is plotted as the number it
    spells (Foxglove's ``+value``).
    """
    topic, rest = foxglove_topic(path), path[len(foxglove_topic(path)):]
    assert topic in messages, f'{path}: nothing was published on {topic}'
    items, pos = [messages[topic]], 0
    while pos < len(rest):
        m = _STEP.match(rest, pos)
        assert m, f'{path}: cannot read {rest[pos:]!r}'
        if m['field']:
            items = [getattr(i, m['field']) for i in items]
        elif m['index'] is not None:
            items = [i[int(m['index'])] for i in items]
        else:
            items = [e for i in items for e in i if getattr(e, m['key']) == m['value']]
        pos = m.end()
    assert len(items) == 1, f'{path}: {len(items)} values on {topic}; expected one'
    return float(items[0])


def plotjuggler_value(name: str, messages: dict) -> float:
    """The number PlotJuggler's ROS parser puts in the series ``name`` for the latest message.

    Its names: ``TOPIC/field/path`` in general, ``TOPIC/JOINT/velocity``
    for a JointState, ``TOPIC/STATUS NAME/KEY`` for a DiagnosticArray
    status without hardware_id (values parsed as numbers).
    """
    topics = [t for t in messages if name.startswith(t + '/')]
    assert topics, f'{name}: no published topic is a prefix of it (published: {sorted(messages)})'
    topic = max(topics, key=len)
    msg, rest = messages[topic], name[len(topic) + 1:]
    kind = type(msg).__name__
    if kind == 'JointState':
        joint, field = rest.split('/')
        assert joint in msg.name, f'{name}: no joint {joint!r} in {list(msg.name)}'
        return float(getattr(msg, field)[list(msg.name).index(joint)])
    if kind == 'DiagnosticArray':
        status_name, key = rest.rsplit('/', 1)
        (status,) = [s for s in msg.status if s.name == status_name and not s.hardware_id]
        values = {kv.key: kv.value for kv in status.values}
        assert key in values, f'{name}: no key {key!r} in {sorted(values)}'
        return float(values[key])
    value = msg
    for field in rest.split('/'):
        value = getattr(value, field)
    return float(value)


def layout_topics() -> set:
    return {foxglove_topic(p) for p in foxglove_paths()}


# ---------------------------------------------------------------------- the files
def test_foxglove_layout_is_json_whose_panels_are_plots_placed_in_the_layout_tree():
    layout = json.loads(FOXGLOVE.read_text())
    panels = layout['configById']
    assert len(panels) == 4 and all(pid.startswith('Plot!') for pid in panels)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node['first']) + leaves(node['second'])

    assert sorted(leaves(layout['layout'])) == sorted(panels)
    for cfg in panels.values():
        assert cfg['paths'] and all(p['enabled'] and p['timestampMethod'] == 'receiveTime'
                                    for p in cfg['paths'])


def test_plotjuggler_layout_is_xml_whose_splitters_hold_what_they_count():
    root = ET.parse(PLOTJUGGLER).getroot()
    assert root.tag == 'root' and root.find('tabbed_widget') is not None
    for splitter in root.iter('DockSplitter'):
        n = int(splitter.get('count'))
        assert len(list(splitter)) == n == len(splitter.get('sizes').split(';'))
        assert math.isclose(sum(float(s) for s in splitter.get('sizes').split(';')), 1.0)
    assert len(root.findall('.//DockArea')) == 4
    streamed = root.find(".//plugin[@ID='ROS2 Topic Subscriber']/selected_topics").get('value')
    assert set(streamed.split(';')) == layout_topics()


def test_the_layouts_plot_the_acceleration_torque_wheel_speed_and_comfort_metrics():
    paths = foxglove_paths()
    for wanted in ('/vehicle/acceleration.accel.linear.x', '/engine/torque_applied.data',
                   '/drivetrain/joint_states.velocity[-1]'):
        assert wanted in paths
    for key in ('a_w', 'running_rms', 'mtvv', 'vdv'):
        assert f'/comfort.status[0].values[:]{{key=="{key}"}}.value' in paths
    assert {c.split('/')[1] for c in plotjuggler_curves()} == {t.split('/')[1] for t in layout_topics()}


# ---------------------------------------------------------------------- against the running set
def _message_class(type_name: str):
    package, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.msg'), name)


def _stop_set(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    """SIGINT to `hil` (it stops its nodes); if it hangs, SIGKILL to it and to every node it started.

    Its nodes run in sessions of their own: killing `hil` or its process group alone would leave
    them running, so they are collected before `hil` dies and waited for.
    """
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        pass
    try:
        family = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
    except psutil.NoSuchProcess:   # it ended just now
        family = []
    for p in family:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(family, timeout=10)
    assert not alive, f'still running after SIGKILL: {alive}'
    return proc.wait()


@pytest.fixture(scope='module')
def live(tmp_path_factory):
    """The HIL set running (realtime, until stopped): the latest message on every layout topic."""
    tmp = tmp_path_factory.mktemp('layouts')
    bag = tmp / 'run.mcap'
    log = open(tmp / 'hil.log', 'w+')
    proc = subprocess.Popen([PYTHON, '-m', 'truck_drivetrain', 'hil', '--clock-mode', 'realtime',
                             '--duration', '0', '--record', str(bag)],
                            stdout=log, stderr=subprocess.STDOUT, cwd=tmp)
    collectors = {}
    try:
        with RosHarness('layout_check') as ros:
            wanted = layout_topics()

            def ready():
                types = dict(ros.node.get_topic_names_and_types())
                for topic in wanted - set(collectors):
                    if topic in types:
                        collectors[topic] = ros.subscribe(topic, _message_class(types[topic][0]), 10)
                comfort = collectors.get('/comfort')
                return (set(collectors) == wanted and all(len(c) for c in collectors.values())
                        and any(s.values for m in comfort.snapshot() for s in m.status))

            ok = ros.wait_until(ready, timeout=90.0, interval=0.2)
            latest = {t: c.snapshot()[-1] for t, c in collectors.items() if len(c)}
            joint_names = list(latest['/drivetrain/joint_states'].name) if ok else []
    finally:
        rc = _stop_set(proc)
        log.seek(0)
        output = log.read()
        log.close()
    assert ok, (f'after 90 s, messages on {sorted(latest)}; the layouts plot {sorted(layout_topics())}'
                f'\n{output[-3000:]}')
    assert rc == 0, output[-3000:]
    return {'messages': latest, 'joint_names': joint_names, 'bag': bag}


def test_every_foxglove_path_is_a_number_on_what_the_package_publishes(live):
    for path in foxglove_paths():
        assert math.isfinite(foxglove_value(path, live['messages'])), path


def test_every_plotjuggler_curve_is_a_number_on_what_the_package_publishes(live):
    for name in plotjuggler_curves():
        assert math.isfinite(plotjuggler_value(name, live['messages'])), name


def test_both_layouts_plot_the_same_curves(live):
    fox = sorted((foxglove_topic(p), foxglove_value(p, live['messages'])) for p in foxglove_paths())
    pj = sorted((next(t for t in live['messages'] if c.startswith(t + '/')),
                 plotjuggler_value(c, live['messages'])) for c in plotjuggler_curves())
    assert fox == pj


def test_a_renamed_topic_or_field_fails_the_check(live):
    text = FOXGLOVE.read_text().replace('/vehicle/acceleration', '/vehicle/accel')
    with pytest.raises(AssertionError, match='nothing was published on /vehicle/accel'):
        [foxglove_value(p, live['messages']) for p in foxglove_paths(text)]
    text = FOXGLOVE.read_text().replace(r'key==\"mtvv\"', r'key==\"MTVV\"')
    assert text != FOXGLOVE.read_text()
    with pytest.raises(AssertionError, match='0 values'):
        [foxglove_value(p, live['messages']) for p in foxglove_paths(text)]
    text = PLOTJUGGLER.read_text().replace('/wheel/velocity', '/wheels/velocity')
    with pytest.raises(AssertionError, match="no joint 'wheels'"):
        [plotjuggler_value(c, live['messages']) for c in plotjuggler_curves(text)]


def test_the_wheel_is_the_last_joint_of_every_model(live, tmp_path):
    # Foxglove cannot pick a JointState entry by name: the layout plots velocity[-1]
    from mcap_ros2.reader import read_ros2_messages
    assert live['joint_names'][-1] == 'wheel'             # series, live
    out = tmp_path / 'paper.mcap'
    run = subprocess.run([PYTHON, '-m', 'truck_drivetrain', 'simulate', '--model', 'paper',
                          '--duration', '0.1', '--out', str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    msg = next(read_ros2_messages(str(out), topics=['/drivetrain/joint_states'])).ros_msg
    assert list(msg.name)[-1] == 'wheel'


def test_the_layouts_read_the_recording_too(live):
    # One layout for live and replay: every plotted topic but the live-only ones is recorded.
    from mcap_ros2.reader import read_ros2_messages
    recorded = {}
    for m in read_ros2_messages(str(live['bag'])):
        recorded[m.channel.topic] = m.ros_msg
    assert layout_topics() - LIVE_ONLY <= set(recorded), sorted(recorded)
    for path in foxglove_paths():
        if foxglove_topic(path) not in LIVE_ONLY:
            assert math.isfinite(foxglove_value(path, recorded)), path
    for name in plotjuggler_curves():
        if name.split('/')[1] not in {t.strip('/') for t in LIVE_ONLY}:
            assert math.isfinite(plotjuggler_value(name, recorded)), name
