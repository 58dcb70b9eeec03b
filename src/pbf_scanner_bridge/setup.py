from setuptools import find_packages, setup

package_name = 'pbf_scanner_bridge'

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
        'Scanner bridge node: turns power tables and the scan plan into SCAN XML and RTC5'
        ' job files.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'scanner_bridge_node = pbf_scanner_bridge.node:main',
        ],
    },
)
