"""A rosmotor observer plugin: the entry point is all rosmotor needs."""
from setuptools import setup

PACKAGE = 'rosmotor_hg_observer'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=[PACKAGE],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='rosmotor maintainers',
    maintainer_email='rosmotor@example.org',
    description='A high-gain velocity observer plugged into rosmotor',
    license='Apache-2.0',
    entry_points={
        'rosmotor.observers': ['hg_observer = rosmotor_hg_observer.hg:HighGainObserver'],
        # Its own executable, so that `ros2 run rosmotor_hg_observer hg_observer` works.
        'console_scripts': ['hg_observer = rosmotor.nodes.observer:main'],
    },
)
