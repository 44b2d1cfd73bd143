"""Build script: an ament_python package that also installs with plain pip."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'truck_drivetrain'

# ROS 2 executables (`ros2 run truck_drivetrain NAME`, or `truck-drivetrain run NAME`).
NODES = {
    'simulator': 'truck_drivetrain.nodes.simulator:main',
    'analyser': 'truck_drivetrain.nodes.analyser:main',
    'bag_player': 'truck_drivetrain.nodes.bag_player:main',
    'torque_profile': 'truck_drivetrain.nodes.torque_profile:main',
    'comfort_controller': 'truck_drivetrain.nodes.comfort_controller:main',
    'comfort_monitor': 'truck_drivetrain.nodes.comfort_monitor:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'numpy>=1.24',
        'scipy>=1.10',
        'matplotlib>=3.6',
        'PyYAML>=6',
        'mcap>=1.1',
        'mcap-ros2-support>=0.5',
        'numba>=0.59',
        'dask[distributed]>=2024.1',
        'pyarrow>=12',          # sweep results as Parquet
        'threadpoolctl>=3',     # one BLAS thread for many small matrices in sweeps
        'pythonfmu>=0.7,<0.8',  # `truck-drivetrain fmu`; its runtime is bundled into each FMU (docs/fmu.md)
        # ROS 2 Jazzy from PyPI wheels; on a colcon/apt install these are already present.
        'ros-jazzy-rclpy',
        'ros-jazzy-common-interfaces',
        'ros-jazzy-rmw-fastrtps-cpp',
    ],
    extras_require={'test': ['pytest>=7', 'colcon-common-extensions', 'psutil',  # psutil: bench/
                            'fmpy>=0.3.20']},  # fmpy: the FMU's test
    zip_safe=True,
    maintainer='truck_drivetrain developers',
    maintainer_email='dev@truck-drivetrain.invalid',
    description='Truck drivetrain torsional vibration simulator, recorder and analyser (ROS 2).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': ['truck-drivetrain = truck_drivetrain.cli:main']
        + [f'{name} = {target}' for name, target in NODES.items()],
    },
)
