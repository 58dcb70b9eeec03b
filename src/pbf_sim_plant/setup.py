from setuptools import find_packages, setup

package_name = 'pbf_sim_plant'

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
        'Simulated PBF plant node: runs SCAN job files through the thermal model and '
        'publishes coaxial melt-pool frames.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'sim_plant_node = pbf_sim_plant.node:main',
        ],
    },
)
