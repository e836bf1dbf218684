from setuptools import find_packages, setup

package_name = 'i2d_common'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    package_data={'i2d_common': ['*.xml']},
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='imagine-to-drive developers',
    maintainer_email='dev@imagine-to-drive.invalid',
    description='Shared ROS helpers of the Imagine-2-Drive stack: the loopback-only DDS profile and environment, image and time conversions, the node main() and stamp pairing.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [

        ],
    },
)
