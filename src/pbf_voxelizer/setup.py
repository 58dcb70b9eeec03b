from setuptools import find_packages, setup

package_name = 'pbf_voxelizer'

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
        'Voxelizer node: turns the melt-pool frames of a layer into its voxel feature map'
        ' y_s = Q y_t.'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'voxelizer_node = pbf_voxelizer.node:main',
        ],
    },
)
