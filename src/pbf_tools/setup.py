from setuptools import find_packages, setup

package_name = 'pbf_tools'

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
    maintainer='PBF spatial control developers',
    maintainer_email='pbf-dev@example.org',
    description=(
        'Workspace tools: the ros2 fallback CLI (run, topic, node, interface, bag) and '
        "the '         'pbf CLI (plan, job, analyze, demo, report, replay)."),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'ros2 = pbf_tools.ros2cli.main:main',
            'pbf = pbf_tools.cli:main',
            'pbf_msg_talker = pbf_tools.ros2cli.peers:talker_main',
            'pbf_msg_listener = pbf_tools.ros2cli.peers:listener_main',
        ],
    },
)
