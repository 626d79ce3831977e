from setuptools import find_packages, setup

package_name = "ibev_plant"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    package_data={package_name: ["data/*.yaml", "data/*.json", "data/*.md"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ibev developers",
    maintainer_email="ibev@example.org",
    description="The IBEV plant models, parameter sets, linearization, integration and the plant node.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "plant = ibev_plant.node:main",
            "ibev-linearize = ibev_plant.cli:main",
            "ibev-fit = ibev_plant.fit:main",
        ],
    },
)
