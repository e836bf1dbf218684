from setuptools import find_packages, setup

package_name = 'i2d_policy'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # the DPA checkpoint `drive` uses by default (models/README.md: how it was trained)
        ('share/' + package_name + '/models', ['models/dpa_default.pt', 'models/README.md']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='imagine-to-drive developers',
    maintainer_email='dev@imagine-to-drive.invalid',
    description='Planners: the diffusion policy actor (DPA) and a rule-based lane-keeping/lane-changing baseline planner, with the shared action discretisation.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'rule_planner = i2d_policy.rule_planner_node:main',
            'dpa_policy = i2d_policy.dpa_policy_node:main',
            'evaluate = i2d_policy.evaluate:main',
        ],
    },
)
