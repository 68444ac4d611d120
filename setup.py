"""Setup for the rosmotor ament_python package."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'rosmotor'
NODES = ('sim_clock', 'plant', 'controller', 'recorder', 'live')
# rosmotor's own observers (group rosmotor.observers); any package can register more.
OBSERVERS = {
    'ii_observer': 'rosmotor.observers.ii:IIObserver',
    'sm_observer': 'rosmotor.observers.sm:SMObserver',
    'ekf_observer': 'rosmotor.observers.ekf:EKFObserver',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml') + glob('config/*.json')),
    ],
    # What pip must bring beside a ROS 2 install (rclpy and the messages come from ROS 2);
    # the exact versions are pinned in constraints.txt.
    install_requires=['setuptools', 'numpy', 'numba', 'PyYAML', 'matplotlib', 'rosbags', 'mcap',
                      'mcap-ros2-support', 'tqdm', 'foxglove-sdk'],
    zip_safe=True,
    maintainer='rosmotor maintainers',
    maintainer_email='rosmotor@example.org',
    description='I&I vs sliding-mode adaptive observers in a ROS 2 closed loop',
    license='Apache-2.0',
    entry_points={
        'console_scripts': ['rosmotor = rosmotor.cli.main:main']
        + ['{0} = rosmotor.nodes.{0}:main'.format(n) for n in NODES]
        + ['observer = rosmotor.nodes.observer:main']
        + ['%s = rosmotor.nodes.observer:main' % n for n in OBSERVERS],
        'rosmotor.observers': ['%s = %s' % item for item in OBSERVERS.items()],
    },
)
