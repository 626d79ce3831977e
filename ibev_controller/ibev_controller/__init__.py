"""LQI and PI speed/torque controllers for the IBEV models, and the controller node.

Pure core (no rclpy):

* :mod:`ibev_controller.design_model` -- model names, speed twins and the paper's printed
  matrices as a ``LinearModel`` (the project's one linear model type,
  ``ibev_msgs_py.linear_model``; every design function takes one, or a dict with its fields);
* :mod:`ibev_controller.lqi` -- ``design_lqi`` (paper (30)-(33), explicit treatment of the
  pure-integrator states, weighting rules: Bryson-normalised by default, the paper's raw
  weights on request; continuous ``K_z`` and the discrete law at the control rate),
  ``LqiDesign``, ``LqiController`` (saturation, conditional-integration anti-windup incl.
  the drive current limit, bumpless start);
* :mod:`ibev_controller.pi` -- ``PiController`` and ``tune_pi`` (the ref. [20] baseline,
  lambda-tuned to the LQI's rise time);
* :mod:`ibev_controller.cli` -- ``ibev-design``.
"""
