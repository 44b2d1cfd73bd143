"""The HIL set: simulator, torque_profile, comfort_controller and comfort_monitor, wired as a closed loop.

    ros2 launch truck_drivetrain hil.launch.py [model:=series] [clock_mode:=lockstep]
        [record_path:=run.mcap] [params_file:=my_truck.yaml] [controller:=true] [duration:=14.0]

torque_profile publishes the driver's tip-in/tip-out on driver/torque;
comfort_controller turns it and the joint states into engine/torque (with
controller:=false it passes the request through: the open loop through the
same node); the simulator records the run; comfort_monitor publishes the
ISO 2631-1 metrics on comfort. The launch ends when the simulator stops
(after ``duration`` s of simulated time; 0: until Ctrl-C).

The same processes, with the same parameters, as ``truck-drivetrain hil``
(truck_drivetrain.commands.hil.hil_set defines the set; test/test_launch.py
checks this file against it).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'truck_drivetrain'


def _nodes(context):
    # Plain values here (not substitutions): the controller's ratio and torque limit follow the
    # truck in the params file, and use_sim_time / pair_driver follow the clock mode.
    from truck_drivetrain.commands.hil import (DRIVER_TOPIC, MANOEUVRE, PUBLISH_RATE,
                                               controller_settings)

    model = LaunchConfiguration('model').perform(context)
    clock_mode = LaunchConfiguration('clock_mode').perform(context)
    params_file = LaunchConfiguration('params_file').perform(context)
    controller = LaunchConfiguration('controller').perform(context) == 'true'  # or 'false'
    duration = float(LaunchConfiguration('duration').perform(context))
    record_path = LaunchConfiguration('record_path').perform(context)
    truck = [params_file] if params_file else []
    ctl = controller_settings(model, params_file or None)
    return [
        Node(package=PACKAGE, executable='simulator', name='truck_drivetrain_sim', output='screen',
             parameters=truck + [{'model': model, 'clock_mode': clock_mode,
                                  'publish_rate': PUBLISH_RATE, 'duration': duration,
                                  'record_path': record_path}],
             # the run is over when the simulator is: stop the others too
             on_exit=[Shutdown(reason='the simulator stopped')]),
        Node(package=PACKAGE, executable='comfort_monitor', name='comfort_monitor', output='screen',
             parameters=[{'sample_rate': PUBLISH_RATE}]),
        Node(package=PACKAGE, executable='comfort_controller', name='comfort_controller',
             output='screen',
             parameters=[{'enabled': controller, 'pair_driver': clock_mode == 'lockstep',
                          'ratio': ctl['ratio'], 'torque_max': ctl['torque_max']}]),
        Node(package=PACKAGE, executable='torque_profile', name='torque_profile', output='screen',
             parameters=[{'manoeuvre': MANOEUVRE['manoeuvre'], 't_on': MANOEUVRE['t_on'],
                          't_off': MANOEUVRE['t_off'], 'rate': PUBLISH_RATE,
                          'use_sim_time': clock_mode != 'realtime'}],
             remappings=[('engine/torque', DRIVER_TOPIC)]),
    ]


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('model', default_value='series', choices=['series', 'paper'],
                              description="simulator model variant ('series' rolls)"),
        DeclareLaunchArgument('clock_mode', default_value='lockstep',
                              choices=['lockstep', 'fast', 'realtime'],
                              description='simulator clock; lockstep: the closed loop reproducible '
                                          'to the bit'),
        DeclareLaunchArgument('record_path', default_value='',
                              description='MCAP file to record the run to (must not exist); '
                                          'empty: no recording'),
        DeclareLaunchArgument('params_file',
                              default_value=PathJoinSubstitution(
                                  [FindPackageShare(PACKAGE), 'config', 'truck.yaml']),
                              description='truck parameters (ROS 2 params YAML) for the simulator '
                                          'and the controller'),
        DeclareLaunchArgument('controller', default_value='true', choices=['true', 'false'],
                              description="false: comfort_controller passes the driver's request "
                                          'through (open loop)'),
        DeclareLaunchArgument('duration', default_value='14.0',
                              description='simulated time after which the run stops [s]; 0: until '
                                          'Ctrl-C'),
        OpaqueFunction(function=_nodes),
    ])
