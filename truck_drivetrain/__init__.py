"""truck_drivetrain: a truck drivetrain's torsional vibrations, simulated, recorded and analysed.

The physics (params, model, integrators, manoeuvres, run, simulation) imports no rclpy;
the ROS 2 nodes live in truck_drivetrain.nodes.
"""
__version__ = '0.1.0'
