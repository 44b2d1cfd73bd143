"""A drive: simulator, driver, amt_controller and comfort_monitor (and comfort_controller), in lockstep.

    ros2 launch truck_drivetrain drive.launch.py [profile:=builtin|SPEED.csv] [comfort:=false]
        [clock_mode:=lockstep] [record_path:=drive.mcap] [params_file:=amt12.yaml] [duration:=230.0]

Wiring (docs/drivetrain_control.md)::

    driver --driver/pedal--> amt_controller --gearbox/command, clutch/command, engine/torque--> simulator
      |  ^                                                                                        |
      |  `------------- sensors/speeds, drivetrain/gearbox <-------------------------------------'
      `--brake/command, road/grade--> simulator
    comfort_monitor <-- vehicle/acceleration, drivetrain/{gearbox,joint_states,clutch,backlash}

With ``comfort:=true`` the AMT's torque goes to ``driver/torque`` and
comfort_controller, between it and the engine, commands ``engine/torque``
(``gearbox_state``: its damping at the engaged gear's ratio, from the
params file's stage tables, held while the gear changes).
The params file (the 12-speed truck by default) is given to the simulator,
the AMT (its gearbox tables, ``i4``, ``clutch_torque_nm``) and the driver
(``r_d``). In lockstep every node pairs the n-th sample with the n-th
input, so a run is reproducible to the bit. The launch ends when the
simulator stops (after ``duration`` s of simulated time).

In lockstep the simulator ticks on a complete set only (``pair_inputs``:
the tick's torque and one message each of ``clutch/command``,
``gearbox/command`` and the driver's ``brake/command`` and ``road/grade``;
DDS keeps no order across topics). ``truck-drivetrain drive`` starts the same set without
launch (truck_drivetrain/commands/drive.py) and reports the shifts.
test/test_amt.py checks what this file starts against the nodes (ast:
launch_ros is not on PyPI).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'truck_drivetrain'
#: The simulator's publish rate, and so the rate of every node of the loop, Hz.
PUBLISH_RATE = 100.0
#: What a lockstep tick takes beside its torque, one message each (as commands/drive.py's PAIRED_INPUTS).
PAIRED_INPUTS = 'clutch,gear,brake,grade'
#: The service brake the driver's stop needs, N·m at the wheels (amt12.yaml leaves it off; as commands/drive.py).
BRAKE_TORQUE_NM = 20000.0


def _nodes(context):
    profile = LaunchConfiguration('profile').perform(context)
    comfort = LaunchConfiguration('comfort').perform(context) == 'true'
    clock_mode = LaunchConfiguration('clock_mode').perform(context)
    params_file = LaunchConfiguration('params_file').perform(context)
    duration = float(LaunchConfiguration('duration').perform(context))
    record_path = LaunchConfiguration('record_path').perform(context)
    truck = [params_file] if params_file else []
    lockstep = clock_mode == 'lockstep'
    nodes = [
        Node(package=PACKAGE, executable='simulator', name='truck_drivetrain_sim', output='screen',
             parameters=truck + [{'model': 'series', 'clock_mode': clock_mode, 'publish_rate': PUBLISH_RATE,
                                  'duration': duration, 'record_path': record_path, 'sensors': True,
                                  'brake_torque_nm': BRAKE_TORQUE_NM,
                                  'pair_inputs': PAIRED_INPUTS if lockstep else ''}],
             on_exit=[Shutdown(reason='the simulator stopped')]),
        Node(package=PACKAGE, executable='comfort_monitor', name='comfort_monitor', output='screen',
             parameters=[{'sample_rate': PUBLISH_RATE}]),
        Node(package=PACKAGE, executable='driver', name='driver', output='screen',
             parameters=truck + [{'profile': profile, 'pair_inputs': lockstep}]),
    ]
    if comfort:
        nodes += [
            Node(package=PACKAGE, executable='comfort_controller', name='comfort_controller',
                 output='screen', parameters=truck + [{
                     'pair_driver': lockstep, 'gearbox_state': True,
                     # through launch and shifts (as commands/drive.py's COMFORT_THROUGH_SHIFTS): the clutch's
                     # measured slip (drivetrain/clutch), slipping above 0.5 rad/s, locked below 0.05 rad/s,
                     # damping faded over 0.3 s, the request's rise after lock limited to 500 N·m/s for 1 s
                     'clutch_state': True, 'slip_threshold': 0.5, 'lock_threshold': 0.05, 'fade_time': 0.3,
                     'recovery_time': 1.0, 'recovery_rate': 500.0,
                     # the engagement after a gear change matched (COMFORT_ENGAGEMENT): the AMT's clutch
                     # command through it; engine_inertia and clutch_capacity at their defaults, amt12's
                     # I_z and clutch_torque_nm
                     'clutch_command': True, 'match_gain': 10.0, 'engage_fraction': 0.7, 'match_rate': 1000.0}]),
            Node(package=PACKAGE, executable='amt_controller', name='amt_controller', output='screen',
                 parameters=truck + [{'pair_inputs': lockstep}],
                 remappings=[('engine/torque', 'driver/torque'), ('clutch/command', 'driver/clutch')]),
        ]
    else:
        nodes.append(Node(package=PACKAGE, executable='amt_controller', name='amt_controller',
                          output='screen', parameters=truck + [{'pair_inputs': lockstep}]))
    return nodes


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('profile', default_value='builtin',
                              description="'builtin' (0 -> 80 km/h -> stop over a hill) or a CSV "
                                          'time_s,speed_mps[,grade_rad]'),
        DeclareLaunchArgument('comfort', default_value='false', choices=['true', 'false'],
                              description='true: comfort_controller between the AMT and the engine'),
        DeclareLaunchArgument('clock_mode', default_value='lockstep',
                              choices=['lockstep', 'fast', 'realtime'],
                              description='simulator clock; lockstep: reproducible to the bit'),
        DeclareLaunchArgument('record_path', default_value='',
                              description='MCAP file to record the run to (must not exist); empty: none'),
        DeclareLaunchArgument('params_file',
                              default_value=PathJoinSubstitution(
                                  [FindPackageShare(PACKAGE), 'config', 'amt12.yaml']),
                              description='truck parameters (ROS 2 params YAML) for the simulator, the AMT '
                                          'and the driver'),
        DeclareLaunchArgument('duration', default_value='230.0',
                              description='simulated time after which the run stops [s] (the built-in '
                                          'drive: 230 s); 0: until Ctrl-C'),
        OpaqueFunction(function=_nodes),
    ])
