"""The simulator node's side of the HIL plant: reading its parameters.

The node declares, coerces and checks the plant's parameters with all the
others (truck_drivetrain.params.node_parameters); :func:`plant_values` reads
them back for :class:`~truck_drivetrain.params.Params`.

Its topics (truck_drivetrain.node_engine.OUTPUTS), every publish period: ``drivetrain/backlash`` (sensor_msgs/JointState,
with backlash: joint ``half_shafts`` position θ rad, velocity θ' rad/s,
effort the half-shaft torque N·m; joint ``play_open`` position 1.0 while the
play is open), and with ``sensors`` true ``sensors/speeds`` (JointState,
joints ``wheel`` and ``flywheel``) and ``sensors/acceleration``
(AccelStamped), stamped with the measurement time. All are recorded.
"""
from __future__ import annotations

from ..params import PLANT_SPECS

__all__ = ['plant_values']


def plant_values(node) -> dict:
    """The plant's parameter values of ``node`` (name -> value, lists as lists of float).

    An empty list in a params file (``engine_speed_rpm: []``) is read by rcl
    as "not set": where rclpy applied the override itself (its public API
    only, rclpy_adapter.parameter_overrides empty) the value is None, the
    empty list it stands for.
    """
    out = {}
    for spec in PLANT_SPECS:
        v = node.get_parameter(spec.name).value
        out[spec.name] = list(v if v is not None else ()) if spec.kind == 'list' else v
    return out
