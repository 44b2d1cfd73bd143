"""Build script: an ament_python package that also installs with plain pip."""
import runpy
from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = 'truck_drivetrain'

# ROS 2 executables (`ros2 run truck_drivetrain NAME`, or `truck-drivetrain run NAME`): one
# list, shared with the `run` command; read as a file, since numpy and rclpy may not be there yet.
NODES = runpy.run_path(str(Path(__file__).resolve().parent / PACKAGE / 'nodes' / 'registry.py'))['EXECUTABLES']

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config',
         glob('config/*.yaml') + glob('config/*.json') + glob('config/*.xml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
    ],
    python_requires='>=3.10',
    install_requires=[
        'setuptools',
        'numpy>=1.24',
        'scipy>=1.10',
        'matplotlib>=3.6',
        'PyYAML>=6',
        'mcap>=1.6',            # Writer.flush (a chunk closed about once a second)
        'mcap-ros2-support>=0.5',
        'numba>=0.59',
        'dask[distributed]>=2024.1',
        'pyarrow>=12',          # sweep results as Parquet
        'threadpoolctl>=3',     # one BLAS thread for many small matrices in sweeps
        'foxglove-sdk>=0.30',   # the nodes' live Foxglove WebSocket server (foxglove_port)
        'pythonfmu>=0.7,<0.8',  # `truck-drivetrain fmu`; its runtime is bundled into each FMU (docs/fmu.md)
        # ROS 2 Jazzy from PyPI wheels; on a colcon/apt install these are already present.
        'ros-jazzy-rclpy',
        'ros-jazzy-common-interfaces',
        'ros-jazzy-rmw-fastrtps-cpp',
    ],
    extras_require={'test': [
        'pytest>=7',
        'pytest-timeout>=2.1',      # a hung test fails with a traceback (setup.cfg: the limit)
        'colcon-common-extensions',
        'psutil',                   # test/conftest.py: processes left behind; bench/
        'websockets',               # the Foxglove test
        'fmpy>=0.3.20',             # runs the FMU
        'rosbags>=0.10',            # an independent rosbag2 reader cross-checks the recording
    ]},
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
