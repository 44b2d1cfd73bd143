"""The package's ROS 2 executables: one list, read by setup.py and by `truck-drivetrain run`.

``EXECUTABLES`` maps an executable's name (``ros2 run truck_drivetrain NAME``,
``truck-drivetrain run NAME``) to its ``module:function`` entry point.
setup.py reads this file with ``runpy.run_path`` before the package's
dependencies are installed, so it holds a plain dict and imports nothing.
A new executable is one line here.
"""

EXECUTABLES = {
    'simulator': 'truck_drivetrain.nodes.simulator:main',
    'simulator_managed': 'truck_drivetrain.nodes.simulator_managed:main',
    'analyser': 'truck_drivetrain.nodes.analyser:main',
    'bag_player': 'truck_drivetrain.nodes.bag_player:main',
    'torque_profile': 'truck_drivetrain.nodes.torque_profile:main',
    'comfort_controller': 'truck_drivetrain.nodes.comfort_controller:main',
    'comfort_monitor': 'truck_drivetrain.nodes.comfort_monitor:main',
    'amt_controller': 'truck_drivetrain.nodes.amt_controller:main',
    'driver': 'truck_drivetrain.nodes.driver:main',
}
