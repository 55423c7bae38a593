from setuptools import find_packages, setup

package_name = 'case_agent'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'tests', 'tests.*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='CASE on ROS 2 developers',
    maintainer_email='dev@case-ros2.invalid',
    description='CASE imitation-learning agent for Craft World and its ROS 2 nodes.',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            # Installed to lib/case_agent (setup.cfg): 'ros2 run case_agent <name>' finds them.
            'policy_node = case_agent.ros.policy_node:main',
            'run_episodes = case_agent.ros.run_episodes:main',
        ],
    },
)
