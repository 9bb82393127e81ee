"""ament_python package: improper_mixer (core + mixer + bag tools) and sim_nodes (demo plants)."""
from glob import glob

from setuptools import setup

package_name = 'improper_mixer'

setup(
    name=package_name,
    version='0.1.0',
    packages=[package_name, 'improper_mixer.bag', 'sim_nodes'],
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*.yaml')),
        ('share/' + package_name + '/launch', glob('launch/*.py')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='improper_mixer developers',
    maintainer_email='dev@improper-mixer.invalid',
    description='Online learning of improper mixtures of base controllers over ROS 2.',
    license='Apache-2.0',
    extras_require={'test': ['pytest', 'hypothesis', 'gymnasium', 'rosbags']},
    entry_points={
        'console_scripts': [
            # ROS executables (ros2 run improper_mixer <name>)
            'mixer = improper_mixer.mixer_node:main',
            'learner = improper_mixer.learner_node:main',  # the fleet's learner (improper_mixer.fleet)
            'fleet_group = improper_mixer.group_process:main',  # one fleet group in one process
            'replay = improper_mixer.bag.replay:main',
            'recorder = improper_mixer.bag.recorder:main',
            'cartpole_sim = sim_nodes.cartpole_node:main',
            'queue_sim = sim_nodes.queue_node:main',
            'linear_feedback_controller = sim_nodes.controller_nodes:linear_feedback_main',
            'queue_controller = sim_nodes.controller_nodes:queue_controller_main',
            # any registered plant / controller kind (parameters plant / kind): a user's plant
            'plant_sim = sim_nodes.sim_node:main',
            'controller = sim_nodes.controller_nodes:main',
            # project commands (also wrapped onto the venv's PATH by scripts/setup.sh)
            'improper-mixer-run = improper_mixer.run:main',
            'improper-mixer-experiment = improper_mixer.experiments:main',
            'improper-mixer-bag = improper_mixer.bag.cli:main',
        ],
        # plant modules (each exports PLANT or PLANTS, improper_mixer.plants.PlantSpec), one entry
        # per plant name and per controller kind they define; a user's package adds its own
        'improper_mixer.plants': [
            'cartpole = sim_nodes.cartpole',
            'linear_feedback = sim_nodes.cartpole',
            'two_queues = sim_nodes.queues',
            'queue = sim_nodes.queues',
            'path_graph = sim_nodes.path_graph',
            'chain_mdp = sim_nodes.finite_mdps',
            'nonconcavity_mdp = sim_nodes.finite_mdps',
            'tabular = sim_nodes.finite_mdps',
        ],
    },
)
