"""rosbag2-layout MCAP recordings, on the ``mcap`` library.

- :mod:`.schemas`  errors, QoS profiles, topic names, schema and channel records
- :mod:`.writer`   :class:`Recorder`: mcap.writer.Writer, plus one bulk path for state rows
- :mod:`.reader`   :class:`BagReader`: mcap's readers, tolerant of truncated files
- :mod:`.signals`  :class:`Signal`: one field over time, decoded in bulk from the CDR bytes

Writing produces what rosbag2's MCAP storage in Jazzy writes, so
``ros2 bag info/play``, Foxglove and PlotJuggler open the file
(shared/INTERFACE.md "Recording (MCAP)").
"""
from .reader import BagReader, TopicInfo, read_signal
from .schemas import DEFAULT_QOS, BagError, RecordingError, qos_profiles_yaml
from .signals import Signal, parse_signal_spec
from .writer import ACCELERATION, JOINT_STATES, TORQUE_APPLIED, Recorder

__all__ = ['Recorder', 'RecordingError', 'BagError', 'BagReader', 'TopicInfo', 'Signal',
           'read_signal', 'parse_signal_spec', 'DEFAULT_QOS', 'qos_profiles_yaml',
           'JOINT_STATES', 'ACCELERATION', 'TORQUE_APPLIED']
