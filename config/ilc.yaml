# Parameters of the ilc node (doc/nodes.md): `ilc --ros-args --params-file config/ilc.yaml`.
# Learning defaults are the core's (TableLearner, IlcUpdate). No PID gains here: each
# trial record carries the controller's gains, and L of eq. (10) is built from them.
# Unknown keys are rejected (the node does not start).
/**/ilc:   # any namespace: one valve, or each of several (launch valves:=N)
  ros__parameters:
    tolerance_pa: 12500.0       # a trial within this of a row pressure is learned there [Pa]
    convergence_tol: 0.03       # relative best-RMSE improvement under which a row converged
    patience: 4                 # trials over which convergence is judged
    rollback_margin: 0.5        # relative RMSE increase over the best that rolls a row back
    grow_after: 2               # trials in a row at a pressure no row covers that add a
                                # row there (extrapolated seed); 0 = the table never grows
    max_rows: 12                # most rows the table grows to
    general_feedforward: true   # fit the generalising feedforward per row, push general.*
    general_learning_gain: 1.0  # share of the way to the joint fit of all references
                                # that a trial of another one moves its row
    profile_rows: false         # true: a trial of another reference learns rows of its
                                # own (pushed as the controller's profile_rows.*) instead
    max_profiles: 8             # most references with rows of their own
    learning_gain: 1.0          # scale of L e in eq. (5), (0, 2); 1 = the paper's law
    q_cutoff_hz: 300.0          # Q of eq. (9) [Hz]
    current_limit: 2.0          # largest |feedforward| of a learned row [A]: the controller's
    table:
      pressures_pa: [0.0, 50000.0, 100000.0, 150000.0, 200000.0, 250000.0, 300000.0]
      sample_rate_hz: 16000.0
    table_file: learned_table.yaml   # default '' (not saved); here saved, atomically, for
                                     # controller --params-file
    controller_node: controller
