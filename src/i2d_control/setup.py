from setuptools import find_packages, setup

package_name = 'i2d_control'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='imagine-to-drive developers',
    maintainer_email='dev@imagine-to-drive.invalid',
    description="PID path follower: turns the planner's waypoint Path into speed and yaw-rate commands.",
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'pid_follower = i2d_control.pid_follower_node:main'
        ],
    },
)
