# Example: the real production bench. Rotary table on Modbus RTU (RS-485 adapter), one
# three-channel SCPI bench supply over LAN, the sensor on a SocketCAN interface (can0, 1 Mbit/s).
# Only this file changes between the simulated station and the real one.
station:
  station_id: BENCH-A
  runs_dir: /var/lib/irhs/runs
  database: /var/lib/irhs/station.sqlite
  report_formats: [html, pdf, json, junit]

hardware:
  table:
    name: table
    driver: modbus_rtu
    settings: {port: /dev/ttyUSB0, baudrate: 115200, unit_id: 1}
  heaters:
    - name: supply1
      driver: scpi
      settings: {host: 192.168.10.21, port: 5025}
  sensor:
    name: sensor
    driver: uds_can
    settings: {interface: socketcan, channel: can0, bitrate: 1000000}

targets:
  - {target: 1, supply: supply1, channel: 1, voltage_v: 24.0, current_limit_a: 2.5, ovp_v: 26.0, ocp_a: 3.0}
  - {target: 2, supply: supply1, channel: 2, voltage_v: 24.0, current_limit_a: 2.5, ovp_v: 26.0, ocp_a: 3.0}
  - {target: 3, supply: supply1, channel: 3, voltage_v: 24.0, current_limit_a: 2.5, ovp_v: 26.0, ocp_a: 3.0}

guess:
  targets: [[0, 0, 10], [0, 0, 10], [0, 0, 10]]
  camera_xyz: [0, 0, 1]
  phi_deg: 180

pose_plan:
  omega_x: {start_deg: 0, stop_deg: 90, step_deg: 5}
  omega_z: {start_deg: 0, stop_deg: 350, step_deg: 10}
  reference: {every_n_poses: 60, max_drift_px: 0.25}

thermal:
  sample_period_s: 10
  window_s: 300
  timeout_s: 3600
  max_heater_on_time_s: 21600

steps:
  identify: {timeout_s: 20, retries: 2, retry_delay_s: 1}
  home: {timeout_s: 300, retries: 1}
  thermal_stability: {timeout_s: 4000}
  sweep: {timeout_s: 36000}
  upload: {timeout_s: 120, retries: 1}

estimator:
  # State your table's construction: "physical" = outer X axis carrying the inner Z axis with the
  # camera (the paper's table, R_P_B = R(Z) R(X)); "printed" = Eq. 4 exactly as printed (R(X) R(Z)).
  # A wrong order cannot pass: the fit does not converge to a small MRE (docs/CONVENTIONS.md).
  axis_order: physical
