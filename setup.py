"""Build script of the poppet_valve_ros ament_python package."""

from glob import glob

from setuptools import find_packages
from setuptools import setup

package_name = 'poppet_valve_ros'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config',
         sorted(glob('config/*.yaml') + glob('config/*.dbc'))),
        ('share/' + package_name + '/launch', sorted(glob('launch/*.launch.py'))),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='poppet_valve_ros developers',
    maintainer_email='dev@poppet-valve.example.org',
    description='PID + ILC lookup-table feedforward position control of a pneumatic '
                'poppet valve over CAN, with a CAN firmware emulator.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'valve_sim = poppet_valve_ros.firmware.valve_sim:main',
            'can_bridge = poppet_valve_ros.nodes.can_bridge:main',
            'controller = poppet_valve_ros.nodes.controller:main',
            'ilc = poppet_valve_ros.nodes.ilc:main',
            'valve_host = poppet_valve_ros.nodes.valve_host:main',
            'experiment = poppet_valve_ros.experiment.experiment:main',
        ],
    },
)
