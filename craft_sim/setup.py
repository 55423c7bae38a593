from setuptools import find_packages, setup

package_name = 'craft_sim'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    # Data files of the core (the rules, craft_sim/world/rules.yaml), for a non-symlink install.
    package_data={package_name + '.world': ['*.yaml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='CASE on ROS 2 developers',
    maintainer_email='dev@case-ros2.invalid',
    description='Craft World gridworld simulator (pure Python core) and its ROS 2 nodes.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            # Installed to lib/craft_sim (setup.cfg): 'ros2 run craft_sim <name>' finds them.
            'sim_node = craft_sim.ros.sim_node:main',
            'reference_server = craft_sim.ros.reference_server:main',
            'bag_recorder = craft_sim.ros.recorder:main',
        ],
    },
)
