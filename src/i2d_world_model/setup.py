from setuptools import find_packages, setup

package_name = 'i2d_world_model'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        # the world model `diffdreamer` serves by default and the latent model for imagination at
        # stride 1 (models/README.md: how they were trained)
        ('share/' + package_name + '/models', ['models/diffdreamer_default.pt', 'models/latent_default.pt',
                                               'models/latent_paper10.pt',
                                               'models/README.md']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='imagine-to-drive developers',
    maintainer_email='dev@imagine-to-drive.invalid',
    description='DiffDreamer: the video-diffusion world model, its training from rosbags, and the imagination service.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            'diffdreamer = i2d_world_model.diffdreamer_node:main',
        ],
    },
)
