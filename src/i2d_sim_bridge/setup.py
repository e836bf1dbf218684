from setuptools import find_packages, setup

package_name = 'i2d_sim_bridge'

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
    description='Simulator bridge over highway-env: a ROS-free driving environment with a front pinhole camera and the paper reward, the sim_bridge node, and the rosbag2 bag_recorder.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'sim_bridge = i2d_sim_bridge.sim_bridge_node:main',
            'bag_recorder = i2d_sim_bridge.bag_recorder_node:main'
        ],
    },
)
