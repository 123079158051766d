# flightd configuration — every key with its default value.
#
# Copy to /etc/flightd/flightd.yaml and change only what differs on your drone; a key you
# leave out takes the default shown here. Unknown keys are errors (a typo must never fall
# back to a default silently). Any key can be overridden on the command line:
#   flightd --config /etc/flightd/flightd.yaml --set vehicle.max_speed_m_s=0.5
#
# Frames: body FLU (x forward, y left, z up, angles CCW from forward, seen from above).
# Geofence and goal use the *engage frame*: origin where the policy took control, forward
# along the heading at that moment, left 90° CCW of it. Altitudes are PX4 local altitudes
# (-down of the local NED frame, normally above the take-off point).

# Names this drone in the Zenoh key space flightd/<vehicle_id>/... (letters, digits, - _)
vehicle_id: drone1

lidar:
  port: /dev/ttyUSB0          # serial device of the RPLIDAR
  baud: auto                  # auto (probe 115200 / 256000) or an integer
  mode: auto                  # scan mode name as the device reports it; auto = typical mode
  mount_yaw_deg: 0.0          # body CCW angle at which the sensor's 0° mark points
  upside_down: false          # sensor mounted upside-down (flips its handedness)
  blanked_sectors_deg: []     # body CCW [start, end] sectors to ignore, e.g. [[40, 50], [130, 140]]
  stale_timeout_s: 0.3        # no revolution for longer than this → hover, then hold
  scan_rate_hz: 10.0          # revolutions per second (the A2's motor default; checked against the policy)

perception:                   # must match the policy's contract (checked at start-up)
  n_beams: 360
  range_min_m: 0.15
  range_max_m: 16.0
  max_fill_gap_beams: 2       # empty runs up to this many beams take the nearer neighbour
  close_gaps_m: null          # gaps narrower than this between two returns read as closed;
  close_gaps_window_deg: null # ... returns at most this far apart. null: the policy's (its
                              # contract says); a value here must equal the policy's

policy:
  path: null                  # ONNX file; null = the policy shipped in the package

vehicle:
  url: udpin://0.0.0.0:14540  # MAVSDK URL; on the Jetson e.g. serial:///dev/ttyTHS1:921600
  engagement: pilot           # pilot: never arms/takes off, flies only once the pilot
                              #        selects OFFBOARD; auto: requests OFFBOARD itself (SITL)
  target_altitude_m: 2.0      # local altitude held while the policy flies
  altitude_gain_per_s: 1.0    # vertical speed = gain × altitude error
  max_speed_m_s: 1.0          # horizontal speed limit on every command
  max_acc_m_s2: null          # horizontal acceleration limit on every command (null: the policy's)
  max_vertical_speed_m_s: 0.5
  health_timeout_s: 30.0      # how long to wait for PX4 health at start-up
  link_timeout_s: 1.0         # no vehicle state for longer than this = link lost

geofence:
  shape: box                  # box or polygon, in the engage frame
  forward_min_m: -5.0         # box extents (shape: box)
  forward_max_m: 60.0
  left_min_m: -10.0
  left_max_m: 10.0
  polygon: []                 # shape: polygon — [[forward_m, left_m], ...], at least 3 vertices
  min_altitude_m: 1.0         # altitude band
  max_altitude_m: 5.0
  margin_m: 1.0               # a breach is declared this far inside the boundary
  breach_action: hold         # after stopping: hold, land or return

goal:
  distance_m: 50.0            # distance along the engage heading; 0 = no goal
  action: hold                # on reaching it, after stopping: hold or land

safety:
  fault_hover_s: 1.0          # stale LiDAR / driver fault / policy failure: hover this long, then hold
  stop_s: 0.5                 # geofence breach / goal: zero velocity this long, then the action
  request_retry_s: 1.0        # repeat an unanswered mode request this often
  offboard_stream_s: 1.0      # auto engagement: stream setpoints this long before OFFBOARD
  takeoff_settle_s: 2.0       # auto engagement: only after PX4 left AUTO.TAKEOFF and the altitude
                              # stayed inside the fence band (less its margin) this long
  settle_vertical_speed_m_s: 0.3  # ... with a vertical speed of at most this ("steady")
  pilot_switch_after_s: 2.0   # pilot engagement: an OFFBOARD seen this soon after the hover stream
                              # started is PX4 returning by itself (failsafe cleared): handed back

telemetry:                    # Zenoh; publish-only unless abort_enabled
  enabled: true
  mode: peer                  # peer or client
  listen: []                  # listen on, e.g. [tcp/0.0.0.0:7447]
  connect: []                 # connect to, e.g. [tcp/192.168.1.10:7447]
  scouting: false             # multicast scouting off: explicit endpoints only
  abort_enabled: false        # true: flightd/<vehicle_id>/abort can stop (never move) the drone;
                              # protect that key with zenoh access control (config_file)
  queue_size: 256             # publish queue; when full the oldest sample is dropped
  config_file: null           # optional full zenoh JSON5 config (TLS, users, access control)
  scan_every: 1               # publish every n-th scan

collision_prevention:         # OBSTACLE_DISTANCE to PX4's collision prevention (CP_DIST > 0)
  enabled: true               # sent at the revolution rate while the LiDAR runs, engaged or not
  sector_deg: 5.0             # width of one sector; 360 / sector_deg of the 72 are used

recorder:                     # the onboard flight log: one MCAP file per flight (Foxglove opens it)
  enabled: true               # real runs record; a dry-run records only with --record [DIR]
  dir: ""                     # "" = $STATE_DIRECTORY/flights (systemd), else
                              # $XDG_STATE_HOME/flightd/flights, else ~/.local/state/flightd/flights
  max_mb: 2048.0              # size budget of the directory; the oldest flight goes first
  flush_s: 1.0                # a power cut loses at most this much
  preroll_s: 5.0              # what came just before the flight started is kept in its file
  linger_s: 5.0               # recording goes on this long after the flight ends (landing, disarm)
  queue_size: 4096            # messages waiting for the writer; when full they are dropped, counted

odometry:                     # LiDAR velocity trim: the autopilot flies its *estimated* velocity,
                              # the trees do not move — two revolutions give the true one
  enabled: true               # add the trim to the command, take it from the policy's velocity
                              # (a dry-run never trims: its vehicle moves, the LiDAR does not)
  max_range_m: 8.0            # returns used for the fit (farther: sparse, noisy, the ground's)
  neighbour_m: 0.3            # a point's surface line runs through scan neighbours this close
  gate_m: [0.3, 0.08]         # pairs farther apart are dropped: first and last ICP iteration
  iterations: 6               # point-to-line ICP iterations per revolution
  huber_m: 0.03               # residuals beyond this weigh less (range noise ≈ 1–2 cm)
  min_pairs: 40               # fewer matched points: no measurement this revolution
  min_information: 8.0        # a scene that fixes a direction more weakly gives none either
  time_constant_s: 0.3        # the trim's low-pass (PX4's estimate error drifts over ≈ 1 s)
  outlier_m_s: 0.4            # a measurement this far from the trim is not believed
  max_trim_m_s: 0.4           # the trim's magnitude at most
  hold_s: 1.0                 # without measurements the trim holds this long ...
  fade_s: 1.0                 # ... then fades to zero over this time
