# Parameters of the controller node (doc/nodes.md): `controller --ros-args --params-file
# config/controller.yaml`. SI units (m, A, s, Pa). Values are the paper's (Sec. VI-C) and
# the node's defaults (gains: controllers.pid.PidGains; loop: control_loop.ControlLoop).
# Unknown keys are rejected (the node does not start).
/**/controller:   # any namespace: one valve, or each of several (launch valves:=N)
  ros__parameters:
    # PID of eq. (8): C(s) = kp + ki/s + kd s/(td s + 1), input error [m], output [A].
    kp: 442.0                   # [A/m]
    ki: 10000.0                 # [A/(m s)]
    kd: 0.819                   # [A s/m]
    td: 0.00066                 # [s]
    current_limit: 2.0          # [A], symmetric
    dither_amplitude: 0.04      # [A], 0 disables
    dither_frequency_hz: 400.0  # [Hz]
    reference:
      type: paper               # paper | step | ramp | multi (start..duration ignored for
                                # paper); reference.* may change between trials
      start: 0.00004            # [m]
      end: 0.00032              # [m]
      rise_time: 0.004          # [s] (ramp time for 'ramp')
      delay: 0.02               # [s]
      duration: 0.2             # [s]
      # multi: levels [m] (the first the start) and step times [s]: set levels and times,
      # then type (or all at once); ignored for the other types.
    feedforward: table          # table (eq. 6) | general (any reference; general.* below,
                                # fitted by the ilc node, plus profile_rows.* of the
                                # reference's own where the ilc node learned them) | none
    sample_rate_hz: 16000.0     # rate of valve/state [Hz]: 16000 in lockstep
    hold_time: 0.1              # [s]
    pressure_window: 0.05       # [s], <= hold_time
    settle_time: 0.05           # [s]
    hold_tolerance: 0.000012    # [m]
    ambient_pressure_pa: 101325.0
    auto_repeat: false
    start_enabled: false        # enable the loop at activation
    autostart: true             # configure + activate at start; false: lifecycle manager
    status_timeout: 0.5         # [s] wait for a valve/status newer than a finished trial
    max_sample_gap: 0.0         # [s]; 0 off (lockstep stamps are wall clock)
    command_deadline: 0.0       # [s]; 0 off (lockstep waits for every command)
    monitor_decimation: 1       # reference/tracking_error every N-th sample, if subscribed
    table:
      # Row pressures dP_init [Pa] (paper Sec. V-B). `rows` left out (default []): all-zero
      # rows (feedback only); the ilc node writes a learned file of the same form (table_file).
      pressures_pa: [0.0, 50000.0, 100000.0, 150000.0, 200000.0, 250000.0, 300000.0]
      sample_rate_hz: 16000.0
