"""The ROS runtime side: the live energy monitor, the composed run and its planner, bags and
their analysis (``ibev-analyse``), the driver contract checker (``ibev-check-driver``)."""
