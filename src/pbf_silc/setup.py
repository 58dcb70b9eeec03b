from setuptools import find_packages, setup

package_name = 'pbf_silc'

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
        'Spatial iterative learning control node: turns a voxel feature map into the next'
        " layer's power table."),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'silc_node = pbf_silc.node:main',
        ],
    },
)
