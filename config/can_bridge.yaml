# Parameters of the can_bridge node (doc/nodes.md); SI units. Unknown keys are rejected.
# Run: can_bridge --ros-args --params-file config/can_bridge.yaml
/**/can_bridge:   # any namespace: one valve, or each of several (launch valves:=N)
  ros__parameters:
    can_interface: virtual          # python-can interface: socketcan, udp_multicast, pcan, ...
    can_channel: vcan0              # python-can channel (vcan0, can0, a multicast group, ...)
    node_id: 1                      # valve node id, 1..15 (read-only)
    supply_node_id: 15              # regulator node id, 1..15; 0: no regulator (read-only)
    bitrate: 0                      # [bit/s]; 0: leave the interface as configured
    fd: false                       # open the bus in CAN FD mode (protocol frames stay classic)
    receive_timeout: 0.05           # [s] bus.recv timeout of the reader thread
    valve_lost_timeout: 0.35        # [s] heartbeat silence (period 0.1 s) before "lost"
    state_timeout: 0.5              # [s] E2E NO_DATA timeout of VALVE_STATE/VALVE_PRESSURE
    reconnect_backoff_initial: 0.1  # [s] first delay before reopening a vanished bus
    reconnect_backoff_max: 5.0      # [s] largest delay (doubles per failure)
    command_deadline: 0.05          # [s] largest age of the answered sample at send time
    diagnostics_period: 1.0         # [s] /diagnostics period
    tick_rate: 16000.0              # [Hz] firmware tick rate (velocity finite difference)
    velocity_cutoff: 1000.0         # [Hz] first-order low-pass of the velocity
    stamp_map_size: 64              # recent valve/state stamps a command may answer
    status_period: 0.02             # [s] largest period of valve/status (also sent on change)
    error_hold: 1.0                 # [s] a bus error keeps the bus state at least "warning"
    bus_off_timeout: 0.5            # [s] bus-off without controller restart -> reopen the bus
    send_failure_limit: 10          # failed sends in a row that declare the bus gone (reopen)
    autostart: true                 # configure + activate at start; false: lifecycle manager
