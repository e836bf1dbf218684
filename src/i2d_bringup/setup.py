from setuptools import find_packages, setup

package_name = 'i2d_bringup'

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
    description='Entry scripts that start and wire the stack (launch is not available), the topic tool standing in for the ros2 CLI, Algorithm 1 (train_i2d), and benchmarks.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'drive = i2d_bringup.drive:main',
            'topic = i2d_bringup.topic_tool:main',
            # the live view in the Foxglove app (drive --view)
            'foxglove_view = i2d_bringup.foxglove_view_node:main',
            # the yardstick and the trainers, on PATH with drive (scripts/env.sh)
            'evaluate = i2d_policy.evaluate:main',
            'train_dpa = i2d_policy.train_dpa:main',
            'train_sb3 = i2d_policy.sb3_baselines:main',
            # Algorithm 1: collection through the graph, DiffDreamer, the DPA in imagination (docs/algorithm1.md)
            'train_i2d = i2d_bringup.train_i2d:main',
        ],
    },
)
