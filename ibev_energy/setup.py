from setuptools import find_packages, setup

package_name = "ibev_energy"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    package_data={package_name: []},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="ibev developers",
    maintainer_email="ibev@example.org",
    description="Energy indices, the offline closed-loop runner, bag recording and analysis, paper reproduction.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "energy_monitor = ibev_energy.monitor.monitor_node:main",
            "composed = ibev_energy.monitor.composed:main",
            "ibev-sim = ibev_energy.offline.sim_cli:main",
            "ibev-sweep-plots = ibev_energy.offline.sweep_plots:main",
            "ibev-analyse = ibev_energy.monitor.analyse:main",
            "ibev-check-driver = ibev_energy.monitor.driver_check_cli:main",
            "ibev-reproduce = ibev_energy.paper.reproduce:main",
        ],
    },
)
