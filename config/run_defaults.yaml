# Node parameters of scripts/run_cycle.sh that do not depend on the scenario.
# run_cycle.sh (through `composed plan`) merges these with the run's values into
# RUN_DIR/params.yaml; the keys "/**/<node>" match the node in any namespace.
# Every value here is a default of the node as well; it is listed to be visible.
/**/profile:
  ros__parameters:
    ready_timeout_s: 60.0        # matching on localhost takes < 2 s; 60 s = fail loudly, not hang
/**/plant:
  ros__parameters:
    u_min: -1.0                  # duty limits of V_m = K_c V_b u_c (ARCHITECTURE.md)
    u_max: 1.0
    max_steps: 0                 # 0: stop at reference/end
    ready_timeout_s: 60.0
    # wall-clock silence of the controller before the safe command (sim: the run then ends
    # as a fault). The node's own default, 2 s, is for a real drive; in a simulation on a
    # shared 2-core machine it tripped with no node dead (four vehicles plus a test suite:
    # no command for 2 s after step 1), so run_cycle.sh allows 10 s.
    watchdog_timeout_s: 10.0
/**/estimator:
  ros__parameters:
    x0_source: plant_state       # as the offline runner: x0 = true initial state on design labels
    output_field: auto
    ready_timeout_s: 60.0
/**/controller:
  ros__parameters:
    u_min: -1.0
    u_max: 1.0
    q_diag: ""                   # empty: the paper's LQI weights of the design model
    ready_timeout_s: 60.0
    # wall-clock silence of the estimator (with references waiting) before the one warning
    # "not commanding". The node's default, 1 s, is for a real drive; a descheduled
    # estimator on a shared 2-core machine was silent 4.4 s with no node dead (load average
    # 20). 5 s keeps the warning ahead of the plant's 10 s watchdog above.
    state_timeout_s: 5.0
