"""Energy indices and run metrics (``metrics``), the offline closed-loop runner (``offline``), the
ROS monitor, bags and analysis (``monitor``), the paper reproduction (``paper``)."""
