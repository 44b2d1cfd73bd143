"""The simulator node alone (``truck_drivetrain_sim``), for your own controller or torque source.

    ros2 launch truck_drivetrain simulator.launch.py [model:=paper] [clock_mode:=realtime]
        [record_path:=run.mcap] [params_file:=my_truck.yaml] [duration:=0.0]

It subscribes engine/torque and engine/throttle and publishes the
drivetrain state (shared/INTERFACE.md, "Simulator node"). The launch ends
when the simulator stops (after ``duration`` s of simulated time; 0: until
Ctrl-C). The parameters are those of the simulator in the HIL set
(truck_drivetrain.commands.hil.hil_set; test/test_launch.py checks them).
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

PACKAGE = 'truck_drivetrain'


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('model', default_value='paper', choices=['paper', 'series'],
                              description="model variant: 'paper' (tied to ground) or 'series' "
                                          '(rolls)'),
        DeclareLaunchArgument('clock_mode', default_value='realtime',
                              choices=['realtime', 'fast', 'lockstep'],
                              description='realtime (wall clock), fast (as fast as it can, /clock) '
                                          'or lockstep (one publish period per command)'),
        DeclareLaunchArgument('record_path', default_value='',
                              description='MCAP file to record the run to (must not exist); '
                                          'empty: no recording'),
        DeclareLaunchArgument('params_file',
                              default_value=PathJoinSubstitution(
                                  [FindPackageShare(PACKAGE), 'config', 'truck.yaml']),
                              description='truck parameters (ROS 2 params YAML)'),
        DeclareLaunchArgument('publish_rate', default_value='100.0',
                              description='publish and record rate [Hz]'),
        DeclareLaunchArgument('duration', default_value='0.0',
                              description='simulated time after which the simulator stops [s]; '
                                          '0: until Ctrl-C'),
        Node(package=PACKAGE, executable='simulator', name='truck_drivetrain_sim', output='screen',
             parameters=[LaunchConfiguration('params_file'), {
                 'model': LaunchConfiguration('model'),
                 'clock_mode': LaunchConfiguration('clock_mode'),
                 'publish_rate': ParameterValue(LaunchConfiguration('publish_rate'), value_type=float),
                 'duration': ParameterValue(LaunchConfiguration('duration'), value_type=float),
                 'record_path': ParameterValue(LaunchConfiguration('record_path'), value_type=str),
             }],
             on_exit=[Shutdown(reason='the simulator stopped')]),
    ])
